"""Shared test set-up: a private ROS domain for each test module."""

import hashlib
import itertools
import os

import pytest

# A distinct ROS_DOMAIN_ID per test process group, so parallel runs or leftover nodes never
# cross-talk; subprocesses started by the tests inherit it. Each test module then gets its own
# domain (below), so a node left over by one module cannot answer another module's calls.
# `make test` runs two pytest-xdist workers (docs/development.md): worker k of n takes the
# k-th of n blocks of the domains 1..200, and the demos it starts run on one of 201..232,
# 201 + (run + k) % 32 with `run` drawn from the session's xdist run id (the workers of one
# session never share it; two sessions on one machine seldom do).
_WORKER = os.environ.get('PYTEST_XDIST_WORKER', '')
_WORKER_INDEX = int(_WORKER[2:]) if _WORKER.startswith('gw') else 0
_WORKERS = int(os.environ.get('PYTEST_XDIST_WORKER_COUNT', '1'))
if not 1 <= _WORKERS <= 32:
    raise RuntimeError(f'at most 32 pytest-xdist workers (got {_WORKERS}): a demo domain '
                       'of 201..232 for each, the last domains Fast DDS gives ports to')
_SPAN = 200 // _WORKERS
_FIRST_DOMAIN = 1 + _WORKER_INDEX * _SPAN
if 'FORCECTL_TEST_DOMAIN_SET' not in os.environ or _WORKER:
    os.environ['ROS_DOMAIN_ID'] = str(_FIRST_DOMAIN + os.getpid() % _SPAN)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    _RUN = int(hashlib.sha1(os.environ.get('PYTEST_XDIST_TESTRUNUID', str(os.getpid()))
                            .encode()).hexdigest(), 16)
    os.environ['FORCECTL_DEMO_DOMAIN'] = str(201 + (_RUN + _WORKER_INDEX) % 32)
    os.environ['FORCECTL_TEST_DOMAIN_SET'] = '1'
os.environ.setdefault('ROS_LOG_DIR', os.path.join('/tmp', f'forcectl_ros_log_{os.getpid()}'))

_SESSION_DOMAIN = int(os.environ['ROS_DOMAIN_ID'])
_NEXT_MODULE = itertools.count()


@pytest.fixture(autouse=True, scope='module')
def _module_ros_domain():
    """Give every test module its own ROS_DOMAIN_ID (in the worker's block), restored after."""
    previous = os.environ.get('ROS_DOMAIN_ID')
    os.environ['ROS_DOMAIN_ID'] = str(
        _FIRST_DOMAIN + (_SESSION_DOMAIN + next(_NEXT_MODULE)) % _SPAN)
    yield
    if previous is None:
        os.environ.pop('ROS_DOMAIN_ID', None)
    else:
        os.environ['ROS_DOMAIN_ID'] = previous


@pytest.fixture
def ros():
    """Yield a node_harness.RosHarness (private context, one executor); close it after."""
    from node_harness import RosHarness

    harness = RosHarness()
    yield harness
    harness.close()


def pytest_collection_modifyitems(config, items):
    """
    Run a test that spins real nodes (marker ``ros``) once more after it failed.

    They run in real time on the machine the suite runs on: on a shared two-core machine a
    process held for a fraction of a second (a timer late, a command past its timeout) fails
    one of them now and then, a different one each time (docs/development.md).  A test that
    fails twice fails; the reruns are listed in the summary.
    """
    if not config.pluginmanager.hasplugin('rerunfailures'):
        return
    for item in items:
        if item.get_closest_marker('ros') is not None and \
                item.get_closest_marker('flaky') is None:
            item.add_marker(pytest.mark.flaky(reruns=1))


_RERUN_FAILURES = []


def pytest_runtest_logreport(report):
    """Keep the failure of every attempt that pytest-rerunfailures ran once more."""
    if report.outcome == 'rerun':
        lines = str(report.longrepr).strip().splitlines()
        errors = [line for line in lines if line.startswith('E ')]
        # where it failed: the test's own line (the crash line may be inside a helper)
        entries = getattr(getattr(report.longrepr, 'reprtraceback', None), 'reprentries', [])
        places = [entry.reprfileloc for entry in entries
                  if getattr(entry, 'reprfileloc', None) is not None]
        where = f'{places[0].path}:{places[0].lineno}: ' if places else ''
        _RERUN_FAILURES.append((report.nodeid, report.when,
                                where + (errors or lines[-1:] or ['?'])[0][:300]))


def pytest_terminal_summary(terminalreporter):
    """List the reruns with what failed the first time (the CI log keeps nothing else)."""
    if _RERUN_FAILURES:
        terminalreporter.section('reruns: what failed the first attempt')
        for nodeid, when, error in _RERUN_FAILURES:
            terminalreporter.write_line(f'{nodeid} ({when}): {error}')
