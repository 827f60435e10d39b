"""Style checks in the spirit of ament's test_flake8 / test_pep257 (ruff plays their part)."""

import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _ruff():
    candidate = os.path.join(os.path.dirname(sys.executable), 'ruff')
    return candidate if os.path.exists(candidate) else shutil.which('ruff')


@pytest.mark.linter
def test_ruff_clean():
    """Flake8 rules, import order, single quotes and pep257 with D213 (pyproject.toml)."""
    ruff = _ruff()
    assert ruff, 'ruff is not installed in the test environment'
    result = subprocess.run([ruff, 'check', 'forcectl_ros', 'test', 'scripts'],
                            cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.mark.linter
def test_every_module_declares_all():
    missing = []
    for folder, _dirs, files in os.walk(os.path.join(ROOT, 'forcectl_ros')):
        for name in files:
            if name.endswith('.py') and name != '__init__.py':
                path = os.path.join(folder, name)
                with open(path, encoding='utf-8') as stream:
                    if '__all__' not in stream.read():
                        missing.append(os.path.relpath(path, ROOT))
    assert not missing, f'modules without __all__: {missing}'
