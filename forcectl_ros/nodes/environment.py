"""
The environment a ROS 2 process of this package reads, checked before ``rclpy.init``.

rcl takes a bad ``ROS_DOMAIN_ID`` or ``ROS_AUTOMATIC_DISCOVERY_RANGE`` in three different
ways: text is an error deep in ``rclpy.init``, a number above 232 starts a node that Fast
DDS cannot give a port (it logs an RTPS error and the node talks to nobody), and an unknown
discovery range (``subnet`` in lower case) is a warning after which it discovers on
localhost only, so two hosts never meet.  The nodes and the ``forcectl`` commands that join
a ROS graph refuse all three at the start instead, with one line naming the variable
(:func:`check_ros_environment`); the variables of this package (``FORCECTL_EXECUTOR``,
``FORCECTL_DEMO_DOMAIN``) are checked the same way.
"""

import os

from ..base.errors import ParameterError

__all__ = ['DOMAIN_ENV', 'DISCOVERY_ENV', 'DISCOVERY_RANGES', 'MAX_DOMAIN_ID', 'EXECUTOR_ENV',
           'EXECUTOR_CHOICES', 'domain_id', 'environment_domain', 'executor_choice',
           'check_ros_environment']

EXECUTOR_ENV = 'FORCECTL_EXECUTOR'
"""Environment variable choosing the executor of the 1 kHz path: ``events`` or ``single``."""

EXECUTOR_CHOICES = ('events', 'single')

DOMAIN_ENV = 'ROS_DOMAIN_ID'
DISCOVERY_ENV = 'ROS_AUTOMATIC_DISCOVERY_RANGE'

MAX_DOMAIN_ID = 232
"""Largest domain id Fast DDS can map to UDP ports (7400 + 250 id + offsets <= 65535)."""

DISCOVERY_RANGES = ('SYSTEM_DEFAULT', 'LOCALHOST', 'SUBNET', 'OFF')
"""The values rcl (Jazzy) accepts for ``ROS_AUTOMATIC_DISCOVERY_RANGE``; empty is the default."""


def domain_id(value, name=DOMAIN_ENV):
    """
    Return ``value`` as a ROS domain id.

    Parameters
    ----------
    value : int or str
        The id, or its text (surrounding blanks allowed).
    name : str
        The variable or option it came from, for the error.

    Returns
    -------
    int
        Within 0..:data:`MAX_DOMAIN_ID`.

    Raises
    ------
    ParameterError
        Not an integer, or out of range (the message names ``name``).
    """
    if isinstance(value, bool):
        raise ParameterError(name, f'must be an integer (got {value!r})')
    if isinstance(value, int):
        number = value
    else:
        try:
            number = int(str(value).strip())
        except ValueError:
            raise ParameterError(name, f'must be an integer (got {value!r})') from None
    if not 0 <= number <= MAX_DOMAIN_ID:
        raise ParameterError(name, f'must be within 0..{MAX_DOMAIN_ID} (got {number})')
    return number


def environment_domain(environ=None, default=0):
    """
    Return the checked ``ROS_DOMAIN_ID`` of ``environ`` (``default`` when unset or empty).

    Raises
    ------
    ParameterError
        As :func:`domain_id`.
    """
    environ = os.environ if environ is None else environ
    text = environ.get(DOMAIN_ENV, '')
    if not text.strip():
        return default
    return domain_id(text, DOMAIN_ENV)


def executor_choice(default, environ=None):
    """
    Return ``FORCECTL_EXECUTOR`` (``'events'`` or ``'single'``), ``default`` when unset.

    Raises
    ------
    ParameterError
        For any other value (the message names the variable).
    """
    environ = os.environ if environ is None else environ
    choice = environ.get(EXECUTOR_ENV, default)
    if choice not in EXECUTOR_CHOICES:
        raise ParameterError(EXECUTOR_ENV, 'must be one of ' + ', '.join(EXECUTOR_CHOICES)
                             + f' (got {choice!r})')
    return choice


def check_ros_environment(environ=None):
    """
    Refuse a ROS environment that rcl or this package would not take as meant.

    ``ROS_DOMAIN_ID`` (:func:`environment_domain`), ``ROS_AUTOMATIC_DISCOVERY_RANGE`` (one
    of :data:`DISCOVERY_RANGES`, or empty) and ``FORCECTL_EXECUTOR``
    (:func:`executor_choice`).

    Parameters
    ----------
    environ : Mapping, optional
        The environment (default ``os.environ``).

    Raises
    ------
    ParameterError
        One line naming the variable and what it must be.
    """
    environ = os.environ if environ is None else environ
    environment_domain(environ)
    discovery = environ.get(DISCOVERY_ENV, '')
    if discovery and discovery not in DISCOVERY_RANGES:
        raise ParameterError(DISCOVERY_ENV, 'must be one of ' + ', '.join(DISCOVERY_RANGES)
                             + f' (got {discovery!r})')
    executor_choice('events', environ)
