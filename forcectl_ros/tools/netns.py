"""
Two hosts on one machine: a robot host and a controller host in network namespaces.

A :class:`Cell` is what a real two-computer cell is on the wire: two Linux network
namespaces (each its own network stack, interfaces, routes and sockets) joined by a veth
pair, the robot host at ``10.77.<n>.1/24``, the controller host at ``10.77.<n>.2/24`` on a
private subnet that exists only inside the two namespaces.  Nothing is connected to the
machine's own network: traffic stays in the namespaces the cell creates, and the cell
removes them again (:meth:`Cell.close`, also at interpreter exit, and namespaces left by a
killed run are removed by the next cell, :func:`remove_stale`).

DDS between the hosts is configured as a user configures it between two computers
(:meth:`Cell.env`): discovery with ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` (multicast),
optionally with ``ROS_STATIC_PEERS`` (unicast; ``multicast=False`` makes a network without
multicast, where only the static peers find each other), and the transport UDPv4 only,
from the shipped Fast DDS profile ``config/fastdds_udpv4.xml`` or from
``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``.  UDPv4 only matters here: the two namespaces share
one kernel and one ``/dev/shm``, and Fast DDS's default shared-memory transport would
carry the samples between them without touching the network (measured: the default
participants of both namespaces map the same ``/dev/shm/fastrtps_port*`` segments).

Needs root (``CAP_NET_ADMIN``/``CAP_SYS_ADMIN``) and iproute2's ``ip``; where namespaces
cannot be made, :class:`Cell` raises :class:`NetnsUnavailable` with the reason.

This is shell code: it runs ``ip`` and starts processes.
"""

import atexit
import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import weakref
from dataclasses import dataclass

__all__ = [
    'PREFIX',
    'PROFILE_ENV',
    'BUILTIN_TRANSPORTS_ENV',
    'DISCOVERY',
    'TRANSPORTS',
    'NetnsUnavailable',
    'Host',
    'Cell',
    'fastdds_profile_path',
    'remove_stale',
    'shared_memory_segments',
]

PREFIX = 'fcnet'
"""Start of the name of every namespace a cell creates: ``fcnet-<pid>-<n>-<role>``."""

PROFILE_ENV = 'FASTRTPS_DEFAULT_PROFILES_FILE'
"""The environment variable Fast DDS 2.14 (ROS 2 Jazzy) reads its default XML profile from."""

BUILTIN_TRANSPORTS_ENV = 'FASTDDS_BUILTIN_TRANSPORTS'
"""Fast DDS's choice of built-in transports (``UDPv4``: no shared memory)."""

DISCOVERY = ('subnet', 'static_peers')
"""Discovery between the hosts: ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` (multicast), or the
same plus ``ROS_STATIC_PEERS`` = the other host's address and ``127.0.0.1`` (unicast; the
static peers replace Fast DDS's default initial peers, so without multicast the processes of
one host find each other only through the loopback entry).

``LOCALHOST`` with static peers also reaches the other host, but rmw_fastrtps of Jazzy then
adds a shared-memory transport of its own to the participant whatever the profile says
(measured: ``/dev/shm/fastrtps_*`` mapped), so between namespaces it is not a network test."""

TRANSPORTS = ('profile', 'builtin', 'default')
"""Transport configuration of a host's processes: the shipped XML profile (UDPv4 only), the
environment variable ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``, or Fast DDS's default (shared
memory and UDPv4: what a process on the same host as its peers runs with)."""

_ROLES = ('robot', 'controller')
_INTERFACES = {'robot': 'to_controller', 'controller': 'to_robot'}
_COUNTER = itertools.count()
_OPEN = weakref.WeakSet()


class NetnsUnavailable(RuntimeError):
    """Network namespaces or veth pairs cannot be made on this machine (the reason)."""


def fastdds_profile_path():
    """
    Return the path of the shipped Fast DDS profile ``config/fastdds_udpv4.xml``.

    Looks next to the source tree first, then in the installed share directory
    (``share/forcectl_ros/config``).
    """
    package_dir = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    candidates = [os.path.join(package_dir, '..', 'config', 'fastdds_udpv4.xml')]
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.append(os.path.join(get_package_share_directory('forcectl_ros'),
                                       'config', 'fastdds_udpv4.xml'))
    except Exception:  # noqa: BLE001 - ament index absent or package not installed
        pass
    for candidate in candidates:
        if os.path.isfile(candidate):
            return os.path.normpath(candidate)
    raise FileNotFoundError('config/fastdds_udpv4.xml: not found next to the sources nor in '
                            'the installed share directory')


def _ip(*args, check=True):
    """Run ``ip ARGS``; raise RuntimeError with ip's message when ``check`` and it fails."""
    done = subprocess.run(['ip', *args], capture_output=True, text=True, timeout=30)
    if check and done.returncode != 0:
        raise RuntimeError(f'ip {" ".join(args)}: {done.stderr.strip() or done.returncode}')
    return done


def _namespaces():
    done = _ip('-j', 'netns', 'list', check=False)
    if done.returncode != 0 or not done.stdout.strip():
        return []
    return [entry['name'] for entry in json.loads(done.stdout)]


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _kill_namespace_processes(netns):
    """SIGKILL what still runs in ``netns`` (only cells start processes there)."""
    done = _ip('netns', 'pids', netns, check=False)
    for word in done.stdout.split():
        try:
            os.kill(int(word), signal.SIGKILL)
        except (ValueError, ProcessLookupError):
            pass


def _delete(netns):
    _kill_namespace_processes(netns)
    _ip('netns', 'delete', netns, check=False)


def remove_stale(prefix=PREFIX):
    """
    Delete the namespaces of cells whose process is gone (a run killed before its cleanup).

    Only names ``<prefix>-<pid>-<n>-<role>`` whose ``pid`` no longer runs are touched.

    Returns
    -------
    list of str
        The namespaces removed.
    """
    removed = []
    for name in _namespaces():
        parts = name.split('-')
        if len(parts) != 4 or parts[0] != prefix or not parts[1].isdigit():
            continue
        if not _alive(int(parts[1])):
            _delete(name)
            removed.append(name)
    return removed


def shared_memory_segments(pid):
    """
    Return the Fast DDS shared-memory segments a process maps (``/dev/shm/fastrtps_*``).

    Empty for a process whose participant uses UDP only; raises ``OSError`` if the process
    is gone.
    """
    with open(f'/proc/{pid}/maps', encoding='ascii', errors='replace') as stream:
        paths = {line.split(None, 5)[5].strip() for line in stream
                 if '/dev/shm/fastrtps_' in line}
    return sorted(paths)


@dataclass(frozen=True)
class Host:
    """
    One host of a :class:`Cell`.

    Attributes
    ----------
    role : str
        ``'robot'`` (the robot's driver and F/T sensor: sim_plant) or ``'controller'``.
    netns : str
        Name of its network namespace.
    interface : str
        Its end of the veth pair.
    address : str
        Its IPv4 address.
    peer_address : str
        The other host's IPv4 address.
    """

    role: str
    netns: str
    interface: str
    address: str
    peer_address: str

    def command(self, argv):
        """
        Return ``argv`` run inside this host's namespace (``ip netns exec``).

        Examples
        --------
        >>> host = Host('robot', 'fcnet-7-0-robot', 'to_controller', '10.77.8.1', '10.77.8.2')
        >>> host.command(['sim_plant', '--ros-args'])
        ['ip', 'netns', 'exec', 'fcnet-7-0-robot', 'sim_plant', '--ros-args']
        """
        return ['ip', 'netns', 'exec', self.netns, *argv]


class Cell:
    """
    A robot host and a controller host joined by a veth pair; a context manager.

    Parameters
    ----------
    multicast : bool
        False makes a network without multicast (``net.ipv4.igmp_max_memberships = 0`` in
        both namespaces: no socket can join a multicast group), where discovery needs
        ``ROS_STATIC_PEERS``.
    prefix : str
        Start of the namespace names.

    Raises
    ------
    NetnsUnavailable
        When the namespaces or the veth pair cannot be made (not root, no ``ip``, a kernel
        without network namespaces or veth).

    Examples
    --------
    >>> with Cell() as cell:                                      # doctest: +SKIP
    ...     env = cell.env(cell.controller, transport='profile')
    ...     proc = cell.start(cell.controller, ['force_controller'], env)
    """

    def __init__(self, *, multicast=True, prefix=PREFIX):
        if not shutil.which('ip'):
            raise NetnsUnavailable('iproute2 "ip" is not installed')
        remove_stale(prefix)
        index = next(_COUNTER)
        subnet = 1 + (os.getpid() + index) % 254
        self.subnet = f'10.77.{subnet}.0/24'
        self.multicast = bool(multicast)
        addresses = {'robot': f'10.77.{subnet}.1', 'controller': f'10.77.{subnet}.2'}
        peers = {'robot': 'controller', 'controller': 'robot'}
        self.robot, self.controller = (
            Host(role=role, netns=f'{prefix}-{os.getpid()}-{index}-{role}',
                 interface=_INTERFACES[role], address=addresses[role],
                 peer_address=addresses[peers[role]])
            for role in _ROLES)
        self._procs = []
        self._created = []
        self._open()

    @property
    def hosts(self):
        """``(robot, controller)``."""
        return (self.robot, self.controller)

    def _open(self):
        robot, controller = self.hosts
        try:
            for host in self.hosts:
                done = _ip('netns', 'add', host.netns, check=False)
                if done.returncode != 0:
                    raise NetnsUnavailable(f'cannot create a network namespace: '
                                           f'{done.stderr.strip()}')
                self._created.append(host.netns)
            done = _ip('-n', robot.netns, 'link', 'add', robot.interface, 'type', 'veth',
                       'peer', 'name', controller.interface, 'netns', controller.netns,
                       check=False)
            if done.returncode != 0:
                raise NetnsUnavailable(f'cannot create a veth pair: {done.stderr.strip()}')
            for host in self.hosts:
                _ip('-n', host.netns, 'addr', 'add', f'{host.address}/24', 'dev',
                    host.interface)
                _ip('-n', host.netns, 'link', 'set', 'lo', 'up')
                _ip('-n', host.netns, 'link', 'set', host.interface, 'up')
            for host in self.hosts:
                self._wait_until_running(host)
            for host in self.hosts:
                if not self.multicast:
                    done = subprocess.run(host.command(
                        [sys.executable, '-c', 'open("/proc/sys/net/ipv4/igmp_max_memberships",'
                         ' "w").write("0")']), capture_output=True, text=True, timeout=30)
                    if done.returncode != 0:
                        raise RuntimeError(f'{host.netns}: cannot disable multicast: '
                                           f'{done.stderr.strip()[-200:]}')
        except BaseException:
            self.close()
            raise
        _OPEN.add(self)

    @staticmethod
    def _wait_until_running(host, timeout=10.0):
        """
        Wait until ``host``'s veth end is operationally up (carrier on both ends).

        The kernel reports the carrier of a new veth pair up to about a second after both
        ends were set up (link events are batched).  Fast DDS takes the interfaces that are
        running when a participant is created and never looks again: a node started
        before that would announce only 127.0.0.1 and never be discovered by the other host
        (measured: every node started within that second stayed alone).
        """
        deadline = time.monotonic() + timeout
        while True:
            done = _ip('-n', host.netns, '-j', 'link', 'show', host.interface)
            if json.loads(done.stdout)[0].get('operstate') == 'UP':
                return
            if time.monotonic() > deadline:
                raise RuntimeError(f'{host.netns}: {host.interface} not up after {timeout:g} s')
            time.sleep(0.01)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def env(self, host, base=None, *, discovery='subnet', transport='profile'):
        """
        Return the environment of a process on ``host``, configured as between two computers.

        Parameters
        ----------
        host : Host
            :attr:`robot` or :attr:`controller`.
        base : dict, optional
            Environment to start from (default ``os.environ``; keeps ``ROS_DOMAIN_ID``).
        discovery : str
            One of :data:`DISCOVERY`.
        transport : str
            One of :data:`TRANSPORTS`.
        """
        if discovery not in DISCOVERY:
            raise ValueError(f'discovery: must be one of {", ".join(DISCOVERY)} '
                             f'(got {discovery!r})')
        if transport not in TRANSPORTS:
            raise ValueError(f'transport: must be one of {", ".join(TRANSPORTS)} '
                             f'(got {transport!r})')
        env = dict(os.environ if base is None else base)
        for key in ('ROS_LOCALHOST_ONLY', 'ROS_STATIC_PEERS', PROFILE_ENV,
                    BUILTIN_TRANSPORTS_ENV):
            env.pop(key, None)
        env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SUBNET'
        if discovery == 'static_peers':
            # The static peers replace Fast DDS's default initial peers: without multicast,
            # processes on this host find each other only through 127.0.0.1 (measured).
            env['ROS_STATIC_PEERS'] = f'{host.peer_address};127.0.0.1'
        if transport == 'profile':
            env[PROFILE_ENV] = fastdds_profile_path()
        elif transport == 'builtin':
            env[BUILTIN_TRANSPORTS_ENV] = 'UDPv4'
        return env

    def start(self, host, argv, env, *, log=None):
        """
        Start ``argv`` inside ``host``'s namespace in a process group of its own.

        ``ip netns exec`` execs the command, so the returned ``Popen``'s ``pid`` is the
        program's own (its CPU time and memory maps can be read from ``/proc``).  Output goes
        to ``log`` (a temporary file by default, readable with :meth:`output`).
        """
        stream = log if log is not None else tempfile.TemporaryFile(mode='w+')
        proc = subprocess.Popen(host.command(argv), stdout=stream, stderr=subprocess.STDOUT,
                                env=env, start_new_session=True)
        proc.log = stream
        proc.own_log = log is None
        self._procs.append(proc)
        return proc

    @staticmethod
    def output(proc):
        """Return what a process started by :meth:`start` has written so far."""
        proc.log.flush()
        proc.log.seek(0)
        return proc.log.read()

    @staticmethod
    def stop(proc, timeout=5.0):
        """SIGINT the process group, SIGKILL after ``timeout`` s; return the exit status."""
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGINT)
                proc.wait(timeout=timeout)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait(timeout=timeout)
        return proc.returncode

    def link_statistics(self, host):
        """
        Return the counters of ``host``'s veth end: ``rx_packets``, ``tx_packets``, bytes.

        Every sample and command between the hosts passes this interface; loopback traffic
        inside a host does not.
        """
        done = _ip('-n', host.netns, '-j', '-s', 'link', 'show', host.interface)
        stats = json.loads(done.stdout)[0]['stats64']
        return {'rx_packets': stats['rx']['packets'], 'tx_packets': stats['tx']['packets'],
                'rx_bytes': stats['rx']['bytes'], 'tx_bytes': stats['tx']['bytes'],
                'rx_dropped': stats['rx']['dropped'], 'tx_dropped': stats['tx']['dropped']}

    def close(self):
        """Stop every process started, delete both namespaces (and with them the veth)."""
        for proc in self._procs:
            try:
                self.stop(proc)
            except (OSError, subprocess.SubprocessError):
                pass
            if proc.own_log:
                proc.log.close()
        self._procs = []
        for netns in self._created:
            _delete(netns)
        self._created = []
        _OPEN.discard(self)


@atexit.register
def _close_open_cells():
    for cell in list(_OPEN):
        cell.close()
