"""
A colcon build of the package in a temporary workspace installs what ``ros2 run`` needs.

The repository's tracked files are copied to ``<ws>/src/forcectl_ros`` (a clone of the
working tree), built with the venv's colcon, and the installed ``force_controller`` is
started from the install space (its own site-packages first on ``PYTHONPATH``, the ament
index of the install on ``AMENT_PREFIX_PATH``) with the installed ``paper.yaml``.
"""

import json
import os
import re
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


def _sourced(workspace, command):
    """Run ``command`` in bash after ``source install/setup.bash``, with no venv on PATH."""
    env = {key: value for key, value in os.environ.items()
           if not key.startswith(('AMENT_', 'COLCON_', 'VIRTUAL_ENV'))}
    env['PATH'] = os.pathsep.join(
        entry for entry in os.environ.get('PATH', '').split(os.pathsep)
        if entry and not os.path.exists(os.path.join(entry, 'forcectl')))
    env.pop('PYTHONPATH', None)
    return subprocess.run(['bash', '-c', f'source install/setup.bash && {command}'],
                          cwd=workspace, env=env, capture_output=True, text=True, timeout=120)


def test_forcectl_is_on_path_in_a_sourced_workspace(workspace):
    prefix = workspace / 'install' / 'forcectl_ros'
    found = _sourced(workspace, 'command -v forcectl')
    assert found.returncode == 0, found.stdout + found.stderr
    assert found.stdout.strip() == str(prefix / 'bin' / 'forcectl')
    assert os.path.realpath(found.stdout.strip()) == str(prefix / 'lib' / 'forcectl_ros' /
                                                         'forcectl')
    run = _sourced(workspace, 'forcectl analyze --json && python3 -c "import forcectl_ros; '
                              'print(forcectl_ros.__file__)"')
    assert run.returncode == 0, run.stderr
    document = json.loads(run.stdout[:run.stdout.rindex('}') + 1])
    assert document['gain_margin'] == pytest.approx(3.581, abs=1e-3)   # installed paper.yaml
    assert run.stdout.strip().splitlines()[-1].startswith(str(prefix / 'lib'))
    # The node executables stay where ros2 run looks, not on PATH.
    assert _sourced(workspace, 'command -v force_controller').returncode == 1


def _params_files_in(text):
    return re.findall(r'--params-file\s+\\?\s*(install/\S+)', text)


@pytest.mark.parametrize('page', ['README.md', 'docs/nodes.md'])
def test_the_driver_swap_command_names_a_file_the_workspace_has(workspace, page):
    paths = _params_files_in(open(os.path.join(REPO, page), encoding='utf-8').read())
    assert paths, f'no install/... --params-file in {page}'
    for path in paths:
        assert (workspace / path).is_file(), path


DEPRECATED = 'ROS_' + 'LOCALHOST_ONLY'
SETS_IT = re.compile(DEPRECATED + r"""\s*(=|:=)|\[['"]""" + DEPRECATED + r"""['"]\]\s*=|"""
                     r"""(setenv|setdefault)\(\s*['"]""" + DEPRECATED + r'|export\s+' +
                     DEPRECATED)


def test_nothing_in_the_tree_uses_the_deprecated_discovery_variable():
    # Jazzy's setting is ROS_AUTOMATIC_DISCOVERY_RANGE; the old one warns on every start.
    offenders = []
    for name in _package_files():
        try:
            text = open(os.path.join(REPO, name), encoding='utf-8').read()
        except UnicodeDecodeError:
            continue
        for number, line in enumerate(text.splitlines(), start=1):
            documented = name.endswith(('.md', '.rst', '.txt', '.yaml', '.xml'))
            if DEPRECATED in line and (documented or SETS_IT.search(line)):
                offenders.append(f'{name}:{number}: {line.strip()}')
    assert offenders == []


def test_the_nodes_get_the_jazzy_discovery_setting_never_the_deprecated_one():
    from forcectl_ros.tools.processes import private_environment

    env = private_environment(17, base={DEPRECATED: '1', 'PATH': '/bin'})
    assert env['ROS_DOMAIN_ID'] == '17'
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert DEPRECATED not in env
