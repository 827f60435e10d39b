"""
Exceptions raised by forcectl_ros at its boundaries.

Every error a user can cause is one of these: it subclasses ``ValueError`` or
``TypeError`` (so generic handlers still work) and its message is one line
naming the offending key and the rule it broke.
"""

import math

__all__ = [
    'checked_number',
    'ForceCtlError',
    'ParameterError',
    'ParameterTypeError',
    'UnknownParameterError',
    'ParamsFileError',
    'InfeasibleDesignError',
    'RecordingError',
]


class ForceCtlError(Exception):
    """Base class of every error forcectl_ros raises on purpose."""


class ParameterError(ForceCtlError, ValueError):
    """
    A parameter value breaks its rule.

    Parameters
    ----------
    key : str
        Dotted parameter name, e.g. ``'plant.stiffness'``.
    rule : str
        What the value must satisfy, e.g. ``'must be > 0 (got -1.0)'``.
    """

    def __init__(self, key, rule):
        self.key = key
        self.rule = rule
        super().__init__(f'{key}: {rule}')


class ParameterTypeError(ForceCtlError, TypeError):
    """
    A parameter value has the wrong type (e.g. text where a number is needed).

    Parameters
    ----------
    key : str
        Dotted parameter name.
    rule : str
        The expected type and what was given.
    """

    def __init__(self, key, rule):
        self.key = key
        self.rule = rule
        super().__init__(f'{key}: {rule}')


class UnknownParameterError(ParameterError):
    """A parameter name that the schema does not know."""

    def __init__(self, key, hint=''):
        rule = 'unknown parameter' + (f' (did you mean {hint!r}?)' if hint else '')
        super().__init__(key, rule)


class ParamsFileError(ForceCtlError, ValueError):
    """A parameters file that is missing, unreadable or not a ROS 2 parameters file."""


class InfeasibleDesignError(ForceCtlError, ValueError):
    """No controller meets the requested constraints; the message says which one fails."""


class RecordingError(ForceCtlError, ValueError):
    """A recording (bag, CSV, time series) that cannot be read or used; the message names it."""


def checked_number(key, value, *, positive=False, nonnegative=False):
    """
    Return ``value`` as a finite float, or raise :class:`ParameterError` naming ``key``.

    Parameters
    ----------
    key : str
        Name of the value in the message (a parameter key, ``'K_GM'``...).
    value : object
        The value to check (anything ``float()`` takes).
    positive, nonnegative : bool
        Also require ``> 0`` or ``>= 0`` (NaN-safe: a NaN fails every rule).
    """
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ParameterError(key, f'must be a number (got {value!r})') from None
    if not math.isfinite(number):
        raise ParameterError(key, f'must be a finite number (got {value!r})')
    if positive and not number > 0.0:
        raise ParameterError(key, f'must be > 0 (got {value!r})')
    if nonnegative and not number >= 0.0:
        raise ParameterError(key, f'must be >= 0 (got {value!r})')
    return number
