"""
A colcon build of the package in a temporary workspace installs what ``ros2 run`` needs.

The repository's tracked files are copied to ``<ws>/src/forcectl_ros`` (a clone of the
working tree), built with the venv's colcon, and the installed ``force_controller`` is
started from the install space (its own site-packages first on ``PYTHONPATH``, the ament
index of the install on ``AMENT_PREFIX_PATH``) with the installed ``paper.yaml``.
"""

import os
import shutil
import signal
import subprocess
import time

import pytest
from node_harness import REPO, VENV_BIN, Processes, RosHarness

pytestmark = [pytest.mark.ros, pytest.mark.slow]

EXECUTABLES = ('force_controller', 'sim_plant', 'design_service')
_SKIP_DIRS = {'.git', '.venv', 'build', 'install', 'log', '__pycache__', '.pytest_cache',
              '.hypothesis'}


def _package_files():
    try:
        listing = subprocess.run(['git', 'ls-files', '-z'], cwd=REPO, check=True,
                                 capture_output=True).stdout.decode()
        files = [name for name in listing.split('\0') if name]
    except (OSError, subprocess.CalledProcessError):
        files = []
        for root, dirs, names in os.walk(REPO):
            dirs[:] = [d for d in dirs if d not in _SKIP_DIRS and not d.endswith('.egg-info')]
            files += [os.path.relpath(os.path.join(root, n), REPO) for n in names]
    return [name for name in files if os.path.isfile(os.path.join(REPO, name))]


@pytest.fixture(scope='module')
def workspace(tmp_path_factory):
    ws = tmp_path_factory.mktemp('colcon_ws')
    src = ws / 'src' / 'forcectl_ros'
    for name in _package_files():
        target = src / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(os.path.join(REPO, name), target)
    env = os.environ.copy()
    env['PATH'] = VENV_BIN + os.pathsep + env.get('PATH', '')
    build = subprocess.run([os.path.join(VENV_BIN, 'colcon'), 'build', '--base-paths', 'src'],
                           cwd=ws, env=env, capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stdout + build.stderr
    return ws


def test_install_layout(workspace):
    prefix = workspace / 'install' / 'forcectl_ros'
    for name in EXECUTABLES:
        path = prefix / 'lib' / 'forcectl_ros' / name
        assert path.is_file(), f'{path} missing'
        assert os.access(path, os.X_OK), f'{path} not executable'
    config = prefix / 'share' / 'forcectl_ros' / 'config' / 'paper.yaml'
    assert config.is_file()
    assert config.read_text() == open(os.path.join(REPO, 'config', 'paper.yaml')).read()
    profile = prefix / 'share' / 'forcectl_ros' / 'config' / 'fastdds_udpv4.xml'
    assert profile.read_text() == open(os.path.join(REPO, 'config', 'fastdds_udpv4.xml')).read()
    assert (prefix / 'share' / 'forcectl_ros' / 'package.xml').is_file()
    marker = prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'forcectl_ros'
    assert marker.is_file()


def test_installed_force_controller_starts_and_stops_on_sigint(workspace):
    prefix = workspace / 'install' / 'forcectl_ros'
    site = next((prefix / 'lib').glob('python3*/site-packages'))
    env = os.environ.copy()
    env['PYTHONPATH'] = str(site) + os.pathsep + env.get('PYTHONPATH', '')
    env['AMENT_PREFIX_PATH'] = str(prefix) + os.pathsep + env.get('AMENT_PREFIX_PATH', '')
    config = prefix / 'share' / 'forcectl_ros' / 'config' / 'paper.yaml'
    # The interpreter of the installed script imports the installed copy, not the source tree.
    where = subprocess.run([os.path.join(VENV_BIN, 'python'), '-c',
                            'import forcectl_ros; print(forcectl_ros.__file__)'],
                           env=env, cwd=workspace, capture_output=True, text=True,
                           check=True).stdout
    assert where.strip().startswith(str(site))
    procs = Processes()
    ros = RosHarness()
    try:
        proc = procs.start(str(prefix / 'lib' / 'forcectl_ros' / 'force_controller'),
                           '--params-file', str(config), '-p', 'pid.kp:=0.003',
                           '-r', '__node:=installed_controller', env=env)

        def up():
            names = ros.client_node.get_node_names_and_namespaces()
            return ('installed_controller', '/') in names

        ros.spin_until(up, 30.0, 'the installed force_controller in the ROS graph')
        deadline = time.monotonic() + 15.0
        while 'ready' not in procs.output(proc) and time.monotonic() < deadline:
            ros.spin_for(0.05)
        output = procs.output(proc)
        assert 'ready' in output, output
        assert proc.poll() is None, output
        proc.send_signal(signal.SIGINT)
        status = proc.wait(timeout=15)
        assert status == 0, procs.output(proc)
        assert 'Traceback' not in procs.output(proc)
    finally:
        ros.close()
        procs.close()
