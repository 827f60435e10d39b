"""
Run the identification fit in a process of its own, away from a control loop's interpreter.

A fit inside the controller's process shares one interpreter lock with the control thread.
The fit's numpy calls release that lock on every array operation, and a busy control thread
(a lockstep plant answers at once, so the loop never idles) takes it back for a whole
thread-switch interval each time: a 0.24 s fit was measured taking 157 s on a node spinning
a lockstep cell, and the control thread's own samples waited behind the fit in turn.  In a
separate process neither waits for the other.

:func:`identify_loop_in_process` sends the record and the parameters (pickled) to
``python -m forcectl_ros.runtime.fit_process`` on its standard input and reads the
:class:`~forcectl_ros.analysis.identification.LoopIdentification` back from its standard
output.  The worker imports only the analysis core (numpy, scipy, python-control), no ROS.
"""

import os
import pickle
import shutil
import subprocess
import sys

import numpy as np

from ..analysis.identification import identify_loop
from ..base.errors import ForceCtlError

__all__ = ['identify_loop_in_process', 'FIT_TIMEOUT', 'FIT_NICENESS']

FIT_TIMEOUT = 60.0
"""Longest time the fit process may take, its start included [s] (a 5 s, 1 kHz record:
about 0.3 s of fit plus about 1 s to start the interpreter and import the core)."""

FIT_NICENESS = 19
"""Niceness of the fit process (``nice -n``): the lowest priority, so it runs on what the
control loop leaves."""

_PACKAGE_PARENT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def identify_loop_in_process(t, command, force, params, *, timeout=FIT_TIMEOUT):
    """
    Identify the loop in a fresh Python process.

    The result is that of :func:`~forcectl_ros.analysis.identification.identify_loop`.

    Parameters
    ----------
    t, command, force : array_like
        The record: time [s], normal velocity command [m/s], raw force [N].
    params : forcectl_ros.base.params.ParameterSet
        The resolved parameters (``identify.*``, ``plant.*``, ``pid.*``, ...).
    timeout : float, optional
        Longest wait for the process [s].

    Returns
    -------
    forcectl_ros.analysis.identification.LoopIdentification

    Raises
    ------
    ForceCtlError
        When the process fails or takes longer than ``timeout`` (the message names the
        cause; an exception the fit raised keeps its type).
    """
    payload = pickle.dumps((np.asarray(t, float), np.asarray(command, float),
                            np.asarray(force, float), params))
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join(
        [_PACKAGE_PARENT] + ([env['PYTHONPATH']] if env.get('PYTHONPATH') else []))
    # At the lowest CPU priority: the interpreter's start and the fit must not take the
    # cores from the control loop that asked for it (a start at normal priority on the
    # two-core machine held a 1 kHz loop for 0.28 s, past its 50 ms watchdog).
    nice = shutil.which('nice')
    command = ([nice, '-n', str(FIT_NICENESS)] if nice else []) + [sys.executable, '-m',
                                                                   __name__]
    try:
        done = subprocess.run(command, input=payload, capture_output=True, timeout=timeout,
                              env=env, check=False)
    except subprocess.TimeoutExpired:
        raise ForceCtlError(f'the identification fit took longer than {timeout:g} s') from None
    if done.returncode != 0 or not done.stdout:
        lines = done.stderr.decode(errors='replace').strip().splitlines()
        raise ForceCtlError(f'the identification fit process failed (exit {done.returncode}): '
                            f'{lines[-1] if lines else "no output"}')
    ok, value = pickle.loads(done.stdout)
    if not ok:
        raise value
    return value


def _main():
    t, command, force, params = pickle.loads(sys.stdin.buffer.read())
    try:
        answer = (True, identify_loop(t, command, force, params))
    except Exception as error:  # noqa: BLE001 - handed to the caller, who raises it
        answer = (False, error)
    sys.stdout.buffer.write(pickle.dumps(answer))
    sys.stdout.buffer.flush()


if __name__ == '__main__':
    _main()
