"""The README is assembled from docs/ and names the two commands first."""

import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_readme_is_up_to_date():
    result = subprocess.run([sys.executable, os.path.join(ROOT, 'scripts', 'build_readme.py'),
                             '--check'], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def test_readme_starts_with_the_two_commands_and_has_the_sections():
    text = open(os.path.join(ROOT, 'README.md'), encoding='utf-8').read()
    first_block = text.split('```bash', 1)[1].split('```', 1)[0]
    assert first_block.strip().splitlines()[0].startswith('make demo')
    assert first_block.strip().splitlines()[1].startswith('make test')
    for heading in ('## ROS 2 workspace', '## Reproduction', '## Safety', '### force_controller',
                    '### sim_plant', '## Benchmarks'):
        assert heading in text, heading


def test_ci_runs_the_readme_test_command():
    script = open(os.path.join(ROOT, '.ci', 'run'), encoding='utf-8').read()
    assert 'make test' in script.split('\n', 3)[-1]
