"""
The base layer: errors, the parameter schema, JSON and number formatting.

Every other layer may import these modules; they import nothing else of the package.
"""
