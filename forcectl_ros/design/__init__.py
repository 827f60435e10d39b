"""
The design layer: gains from specifications, and the documents several programs serve.

Spec-based tuning (the paper's pidTuner step), the speed-maximising design with its check
simulation, and the analysis, design and identification documents that the CLI, the report
and the design service all return.  Imports the base, analysis and runtime layers; never
rclpy, matplotlib, the nodes or the tools.
"""
