"""
The folder rule is the import rule: each layer imports only the layers below it, and no cycles.

Layers, bottom up: ``base`` < ``analysis`` < ``runtime`` < ``design`` < ``nodes`` < ``tools``.
A module may import its own layer and the layers below.  The core (base, analysis, runtime,
design) imports no ROS package and no matplotlib; the nodes import no tool.  Every import is
read from the source with :mod:`ast` (module level and inside functions alike), and a fresh
interpreter checks what importing the core really loads.
"""

import ast
import importlib
import json
import os
import subprocess
import sys
import textwrap

import pytest

import forcectl_ros

LAYERS = ('base', 'analysis', 'runtime', 'design', 'nodes', 'tools')
CORE_LAYERS = ('base', 'analysis', 'runtime', 'design')
FORBIDDEN_IN_CORE = ('rclpy', 'rcl_interfaces', 'geometry_msgs', 'std_msgs', 'std_srvs',
                     'diagnostic_msgs', 'builtin_interfaces', 'matplotlib', 'rosbags', 'mcap',
                     'mcap_ros2')
PACKAGE_DIR = os.path.dirname(os.path.abspath(forcectl_ros.__file__))


def package_modules(package_dir, package='forcectl_ros'):
    """Return ``{dotted module name: source path}`` for every module under ``package_dir``."""
    modules = {}
    for folder, dirs, files in os.walk(package_dir):
        dirs[:] = [d for d in dirs if d != '__pycache__']
        for name in files:
            if not name.endswith('.py'):
                continue
            relative = os.path.relpath(os.path.join(folder, name), package_dir)[:-3]
            parts = [package] + relative.split(os.sep)
            if parts[-1] == '__init__':
                parts.pop()
            modules['.'.join(parts)] = os.path.join(folder, name)
    return modules


def imports_of(name, path, modules):
    """
    Return the imports of one module: ``(package modules, external top-level names)``.

    ``from .x import y`` counts as an import of module ``.x.y`` when that is a module of the
    package, else of ``.x``.
    """
    is_package = path.endswith('__init__.py')
    here = name.split('.') if is_package else name.split('.')[:-1]
    internal, external = set(), set()
    for node in ast.walk(ast.parse(open(path, encoding='utf-8').read(), path)):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[:len(here) - (node.level - 1)]
                target = '.'.join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            targets = [f'{target}.{alias.name}' if f'{target}.{alias.name}' in modules
                       else target for alias in node.names]
        else:
            continue
        for target in targets:
            if target.split('.')[0] == name.split('.')[0]:
                while target not in modules and '.' in target:
                    target = target.rsplit('.', 1)[0]
                internal.add(target)
            else:
                external.add(target.split('.')[0])
    internal.discard(name)
    return internal, external


def layer_of(name):
    """Return the layer of a dotted module name (``''`` for the top-level package)."""
    parts = name.split('.')
    return parts[1] if len(parts) > 1 else ''


def layer_violations(modules):
    """Return one line per import that breaks the layer rule."""
    problems = []
    for name, path in sorted(modules.items()):
        layer = layer_of(name)
        if name.count('.') == 1 and not path.endswith('__init__.py'):
            problems.append(f'{name}: a module outside the layers {LAYERS}')
            continue
        internal, external = imports_of(name, path, modules)
        rank = LAYERS.index(layer) if layer in LAYERS else -1
        for target in sorted(internal):
            target_layer = layer_of(target)
            if target_layer == '':  # the package itself (__version__)
                continue
            if target_layer not in LAYERS or LAYERS.index(target_layer) > rank:
                problems.append(f'{name} ({layer or "top"}) imports {target} ({target_layer})')
        if layer in CORE_LAYERS or layer == '':
            for package in sorted(external & set(FORBIDDEN_IN_CORE)):
                problems.append(f'{name} ({layer or "top"}) imports {package}')
    return problems


def import_cycles(modules):
    """Return the import cycles among the modules (strongly connected components > 1)."""
    graph = {name: sorted(imports_of(name, path, modules)[0]) for name, path in modules.items()}
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []

    def visit(node):
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for successor in graph.get(node, ()):
            if successor not in index:
                visit(successor)
                low[node] = min(low[node], low[successor])
            elif successor in on_stack:
                low[node] = min(low[node], index[successor])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for name in sorted(graph):
        if name not in index:
            visit(name)
    return cycles


MODULES = package_modules(PACKAGE_DIR)


def test_every_layer_exists_and_holds_modules():
    for layer in LAYERS:
        assert any(layer_of(name) == layer and name.count('.') == 2 for name in MODULES), layer


def test_each_layer_imports_only_the_layers_below():
    assert layer_violations(MODULES) == []


def test_no_import_cycles_among_the_package_modules():
    assert import_cycles(MODULES) == []


@pytest.fixture()
def fake_package(tmp_path):
    """Write a small package with one upward import, one ROS import in the core, a cycle."""
    root = tmp_path / 'fake'
    sources = {
        '__init__.py': '',
        'base/__init__.py': '',
        'base/errors.py': '',
        'analysis/__init__.py': '',
        'analysis/model.py': 'from ..base import errors\nfrom . import margins\n',
        'analysis/margins.py': 'def f():\n    from .model import g\n',
        'runtime/__init__.py': '',
        'runtime/law.py': 'import rclpy\nfrom ..tools.cli import main\n',
        'tools/__init__.py': '',
        'tools/cli.py': 'import matplotlib\nfrom ..runtime.law import x\n',
        'stray.py': '',
    }
    for relative, text in sources.items():
        path = root / relative
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return package_modules(str(root), 'fake')


def test_the_checker_sees_upward_imports_core_ros_imports_and_stray_modules(fake_package):
    assert layer_violations(fake_package) == [
        'fake.runtime.law (runtime) imports fake.tools.cli (tools)',
        'fake.runtime.law (runtime) imports rclpy',
        "fake.stray: a module outside the layers ('base', 'analysis', 'runtime', 'design', "
        "'nodes', 'tools')",
    ]


def test_the_checker_sees_cycles_also_through_function_level_imports(fake_package):
    assert sorted(import_cycles(fake_package)) == [
        ['fake.analysis.margins', 'fake.analysis.model'],
        ['fake.runtime.law', 'fake.tools.cli'],
    ]


# One fresh interpreter imports the core modules one after the other and records, after
# each, which forbidden packages are loaded (the first module to load one is named).
_PROBE = textwrap.dedent("""
    import importlib, json, sys
    seen = {}
    for name in NAMES:
        importlib.import_module(name)
        seen[name] = [m for m in FORBIDDEN if m in sys.modules]
    print(json.dumps(seen))
""")
CORE_MODULES = sorted(name for name in MODULES if layer_of(name) in CORE_LAYERS)


@pytest.fixture(scope='module')
def loaded():
    code = f'NAMES = {CORE_MODULES!r}\nFORBIDDEN = {FORBIDDEN_IN_CORE!r}\n' + _PROBE
    result = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                            timeout=120, check=True)
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize('name', CORE_MODULES)
def test_importing_a_core_module_loads_no_ros_and_no_matplotlib(name, loaded):
    assert loaded[name] == []


def test_the_probe_would_see_a_forbidden_import():
    code = ('import json, sys, matplotlib\n'
            f'print(json.dumps([m for m in {FORBIDDEN_IN_CORE!r} if m in sys.modules]))')
    result = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                            timeout=60, check=True)
    assert json.loads(result.stdout.strip()) == ['matplotlib']


def test_the_console_scripts_point_at_existing_functions():
    from importlib.metadata import entry_points

    scripts = {ep.name: ep.value for ep in entry_points(group='console_scripts')
               if ep.value.startswith('forcectl_ros.')}
    assert set(scripts) >= {'forcectl', 'force_controller', 'sim_plant', 'design_service'}
    for value in scripts.values():
        module, function = value.split(':')
        assert callable(getattr(importlib.import_module(module), function)), value
