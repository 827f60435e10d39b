"""
Node processes for the tools that start the nodes (``forcectl demo``, ``forcectl sim``).

Each node executable runs in its own process group (a new session) with its output in a
log file; :func:`stop_all` stops a set of them together (SIGINT, then SIGTERM, then
SIGKILL).  :func:`private_environment` is the environment they get: a ``ROS_DOMAIN_ID``,
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (never the deprecated ``ROS_LOCALHOST_ONLY``,
which is removed if the caller had it, so Jazzy does not warn in every node) and
unbuffered output.
"""

import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field

from ..base.errors import ForceCtlError

__all__ = ['NodeProcess', 'stop_all', 'executable', 'private_environment', 'demo_domain_id',
           'ros_value', 'DEPRECATED_DISCOVERY']

DEPRECATED_DISCOVERY = 'ROS_' + 'LOCALHOST_ONLY'
"""The variable Jazzy deprecates (warns on every start): removed from the nodes' environment."""


def private_environment(domain, *, log_dir=None, base=None):
    """
    Return the environment for node processes on a private, localhost-only ROS domain.

    Parameters
    ----------
    domain : int
        ``ROS_DOMAIN_ID``.
    log_dir : str, optional
        ``ROS_LOG_DIR`` (kept from ``base`` if it has one).
    base : mapping, optional
        Environment to start from (default ``os.environ``).
    """
    env = dict(os.environ if base is None else base)
    env.pop(DEPRECATED_DISCOVERY, None)
    env['ROS_DOMAIN_ID'] = str(int(domain))
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['PYTHONUNBUFFERED'] = '1'
    if log_dir is not None:
        env.setdefault('ROS_LOG_DIR', log_dir)
    return env


def ros_value(value):
    """Return ``value`` as the text of a ROS ``-p key:=value`` rule (YAML)."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(ros_value(item) for item in value) + ']'
    return str(value)


def demo_domain_id(pid=None):
    """
    Return the private ROS domain of a demo run: ``FORCECTL_DEMO_DOMAIN`` or from the pid.

    The ids 1..100 are inside the range every RMW accepts and avoid the default 0; the
    caller's own ``ROS_DOMAIN_ID`` (a test session, a running system) is skipped.
    """
    from ..nodes.environment import domain_id

    override = os.environ.get('FORCECTL_DEMO_DOMAIN', '')
    if override.strip():
        return domain_id(override, 'FORCECTL_DEMO_DOMAIN')
    domain = 1 + (os.getpid() if pid is None else pid) % 100
    if os.environ.get('ROS_DOMAIN_ID') == str(domain):
        domain = 1 + domain % 100
    return domain


def executable(name):
    """Return the path of a node executable: next to this interpreter, else on PATH."""
    here = os.path.join(os.path.dirname(sys.executable), name)
    if os.path.isfile(here) and os.access(here, os.X_OK):
        return here
    found = shutil.which(name)
    if not found:
        raise ForceCtlError(f'{name}: executable not found next to {sys.executable} nor on PATH '
                        '(run `make venv` or `pip install -e .`)')
    return found


def _die_with_parent():
    """In the child before ``exec``: SIGTERM when the parent dies (Linux ``PR_SET_PDEATHSIG``)."""
    try:
        import ctypes

        # PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        pass


@dataclass
class NodeProcess:
    """
    One node executable run in its own process group, output in a log file.

    Attributes
    ----------
    name : str
    command : list of str
    log_path : str
    process : subprocess.Popen or None
    """

    name: str
    command: list
    log_path: str
    process: object = None
    _log: object = field(default=None, repr=False)

    def start(self, env):
        """Start the process (new session: its own process group)."""
        self._log = open(self.log_path, 'w', encoding='utf-8')  # noqa: SIM115 - kept open
        # Its own session (a Ctrl-C of the caller's terminal is the caller's to pass on), but
        # it dies with the caller: a demo process that crashed left force_controller and
        # design_service running for an hour, in its ROS domain, at 15 % of a core each.
        self.process = subprocess.Popen(self.command, stdout=self._log,
                                        stderr=subprocess.STDOUT, env=env,
                                        start_new_session=True, preexec_fn=_die_with_parent)

    def alive(self):
        """Return True while the process runs."""
        return self.process is not None and self.process.poll() is None

    def tail(self, lines=6):
        """Return the last ``lines`` lines of its log."""
        try:
            with open(self.log_path, encoding='utf-8', errors='replace') as stream:
                text = stream.read().splitlines()
        except OSError:
            return []
        return [line for line in text if line.strip()][-lines:]

    def failure(self):
        """Describe the exit of a dead process, with its last log lines."""
        code = self.process.returncode if self.process is not None else None
        tail = '\n    '.join(self.tail()) or '(no output)'
        return f'{self.name} exited with status {code}; last lines of {self.log_path}:\n' \
               f'    {tail}'

    def signal(self, sig):
        """Send ``sig`` to the process group if the process still runs."""
        if self.alive():
            try:
                os.killpg(self.process.pid, sig)
            except ProcessLookupError:
                pass

    def close_log(self):
        """Close the log file."""
        if self._log is not None:
            self._log.close()
            self._log = None


def stop_all(processes, timeout=3.0):
    """
    Stop the processes' groups together: SIGINT, then SIGTERM, then SIGKILL.

    Parameters
    ----------
    processes : sequence of NodeProcess
    timeout : float
        Wait after SIGINT [s]; 2 s more after SIGTERM and after SIGKILL.
    """
    for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 2.0), (signal.SIGKILL, 2.0)):
        running = [p for p in processes if p.alive()]
        if not running:
            break
        for process in running:
            process.signal(sig)
        deadline = time.monotonic() + wait
        for process in running:
            try:
                process.process.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
    for process in processes:
        if process.process is not None and process.process.poll() is None:
            process.process.wait()
        process.close_log()
