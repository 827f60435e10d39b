"""
Exceptions raised by forcectl_ros at its boundaries.

Every error a user can cause is one of these: it subclasses ``ValueError`` or
``TypeError`` (so generic handlers still work) and its message is one line
naming the offending key and the rule it broke.
"""

__all__ = [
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
