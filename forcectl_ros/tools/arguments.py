"""
Argument types shared by the ``forcectl`` commands and the bench's helper processes.

A number that is no number, or not finite (``inf``, ``nan``), is refused while the
command line is parsed: ``forcectl: error: argument --wait: must be a finite number
(got 'inf')``, exit 2, before anything starts.
"""

import argparse
import math

__all__ = ['finite_number']


def finite_number(text):
    """
    Parse one finite number (an ``argparse`` type).

    Parameters
    ----------
    text : str

    Returns
    -------
    float

    Raises
    ------
    argparse.ArgumentTypeError
        ``text`` is no number or not finite.
    """
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'must be a number (got {text!r})') from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f'must be a finite number (got {text!r})')
    return value
