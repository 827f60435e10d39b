"""The core (analysis, design, simulation, control law) imports neither rclpy nor matplotlib."""

import importlib.util
import json
import subprocess
import sys

import pytest

CORE = ['analysis.model', 'analysis.margins', 'analysis.disturbance', 'analysis.speed',
        'analysis.rootlocus', 'analysis.stepmetrics', 'base.params',
        'base.errors', 'design.tuning',
        'design.speed_design', 'runtime.control_law', 'runtime.supervisor',
        'runtime.plant', 'runtime.simulation']
FORBIDDEN = ('rclpy', 'matplotlib')

# One fresh interpreter imports the present core modules one after the other and records,
# after each, which forbidden packages are loaded (the first module to load one is named).
_PROBE = """
import importlib, json, sys
seen = {}
for name in NAMES:
    importlib.import_module('forcectl_ros.' + name)
    seen[name] = [m for m in FORBIDDEN if m in sys.modules]
print(json.dumps(seen))
"""


def _present():
    return [name for name in CORE if importlib.util.find_spec(f'forcectl_ros.{name}')]


@pytest.fixture(scope='module')
def loaded():
    code = f'NAMES = {_present()!r}\nFORBIDDEN = {FORBIDDEN!r}\n' + _PROBE
    result = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                            timeout=120, check=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


def test_the_analysis_modules_exist():
    present = _present()
    for name in ('analysis.model', 'analysis.margins', 'analysis.disturbance',
                 'base.params', 'base.errors'):
        assert name in present


@pytest.mark.parametrize('name', CORE)
def test_core_module_imports_neither_rclpy_nor_matplotlib(name, loaded):
    if importlib.util.find_spec(f'forcectl_ros.{name}') is None:
        pytest.skip(f'forcectl_ros.{name} does not exist yet')
    assert loaded[name] == []


def test_the_probe_would_see_a_forbidden_import():
    code = ('import json, sys, matplotlib\n'
            f'print(json.dumps([m for m in {FORBIDDEN!r} if m in sys.modules]))')
    result = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                            timeout=60, check=True)
    assert json.loads(result.stdout.strip()) == ['matplotlib']
