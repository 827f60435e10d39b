"""The Examples sections of the docstrings run and print what they say."""

import doctest
import importlib
import pkgutil

import pytest

import forcectl_ros

MODULES = sorted(info.name for info in pkgutil.walk_packages(forcectl_ros.__path__,
                                                              'forcectl_ros.'))


def _examples(name):
    module = importlib.import_module(name)
    return [test for test in doctest.DocTestFinder().find(module) if test.examples]


WITH_EXAMPLES = [name for name in MODULES if _examples(name)]


def test_the_core_has_examples():
    assert {'forcectl_ros.analysis.margins',
            'forcectl_ros.runtime.control_law'} <= set(WITH_EXAMPLES)


@pytest.mark.parametrize('name', WITH_EXAMPLES)
def test_docstring_examples(name):
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    for test in _examples(name):
        runner.run(test)
    result = runner.summarize(verbose=False)
    assert result.attempted > 0 and result.failed == 0, f'{name}: {result}'
