"""
Short text for numbers in the CLI's tables and the HTML report.

One rule everywhere: ``digits`` significant digits, integers (counts) in full,
``inf``/``-inf`` for no margin, ``nan`` for undefined, ``-`` for a missing value.
"""

import math
import numbers

__all__ = ['format_value']


def format_value(value, digits=4, *, true='yes', false='no'):
    """
    Return ``value`` as short text.

    Parameters
    ----------
    value : object
        A number (Python or numpy), a bool, None or anything else (``str()``).
    digits : int
        Significant digits of a finite number.
    true, false : str
        Text of a bool.

    Examples
    --------
    >>> [format_value(v) for v in (0.0041210, float('inf'), float('nan'), None, True, 'PD')]
    ['0.004121', 'inf', 'nan', '-', 'yes', 'PD']
    >>> format_value(31001)
    '31001'
    """
    if value is None:
        return '-'
    if isinstance(value, bool):
        return true if value else false
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        value = float(value)
        if math.isnan(value):
            return 'nan'
        if math.isinf(value):
            return 'inf' if value > 0 else '-inf'
        return f'{value:.{digits}g}'
    return str(value)
