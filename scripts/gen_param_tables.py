#!/usr/bin/env python3
"""
Write the parameter tables of the documents from the one schema (forcectl_ros.base.params).

Each table sits between the lines ``<!-- BEGIN PARAMS <node> [<prefix> ...] -->`` and
``<!-- END PARAMS <node> [<prefix> ...] -->`` and is replaced in place: all parameters of the
node, or only those whose names start with one of the prefixes (``safety.``).  Without file
arguments every ``README.md`` and ``docs/*.md`` is processed.  ``--check`` only compares and
exits 1 if a table is stale (the test suite runs it, so no document drifts from the schema).

Usage: ``python scripts/gen_param_tables.py [--check] [FILE ...]``
"""

import argparse
import glob
import os
import re
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from forcectl_ros.base.params import CONTROLLER, DESIGN, PLANT, specs_for  # noqa: E402

ROOT = os.path.dirname(HERE)
MARKER = re.compile(r'^<!-- BEGIN PARAMS (\w+)((?: [\w.]+)*) -->$.*?^<!-- END PARAMS \1\2 -->$',
                    re.S | re.M)

__all__ = ['documents', 'main', 'render', 'table']


def documents():
    """Return the README and every ``docs/*.md``, sorted, as absolute paths."""
    return [os.path.join(ROOT, 'README.md')] + sorted(glob.glob(os.path.join(ROOT, 'docs',
                                                                              '*.md')))


def _read_only_sets():
    from forcectl_ros.nodes import force_controller, sim_plant

    return {
        CONTROLLER: frozenset(force_controller.READ_ONLY),
        PLANT: frozenset(sim_plant.READ_ONLY),
        DESIGN: frozenset(),
    }


def _value(value):
    if isinstance(value, bool):
        return '`true`' if value else '`false`'
    if isinstance(value, str):
        return f'`{value!r}`' if value == '' else f'`{value}`'
    if isinstance(value, tuple):
        return '`[' + ', '.join(f'{item:g}' for item in value) + ']`'
    return f'`{value:g}`' if isinstance(value, float) else f'`{value}`'


def _cell(text):
    return text.replace('|', '\\|')


def table(scope, prefixes=()):
    """
    Return the Markdown table of one node's parameters.

    Columns: name, type, default, rule, when it can change (``start only`` for the
    node's read-only keys, else ``live``), description.  With ``prefixes`` only the names
    that start with one of them.
    """
    read_only_sets = _read_only_sets()
    if scope not in read_only_sets:
        raise SystemExit(f'gen_param_tables.py: unknown node {scope!r} in a PARAMS marker '
                         f'(one of {", ".join(sorted(read_only_sets))})')
    read_only = read_only_sets[scope]
    lines = ['| Parameter | Type | Default | Rule | Change | Description |',
             '|---|---|---|---|---|---|']
    for name, spec in specs_for(scope).items():
        if prefixes and not name.startswith(tuple(prefixes)):
            continue
        change = 'start only' if name in read_only else 'live'
        rule = spec.rule_text()
        if name == 'force_sign':
            rule = '+1 or -1'
        elif rule.startswith('a '):
            rule = 'any ' + rule[2:]
        lines.append(f'| `{name}` | {spec.type_name} | {_value(spec.default)} | '
                     f'{_cell(rule)} | {change} | {_cell(spec.description)} |')
    return '\n'.join(lines)


def render(text):
    """Return ``text`` with every parameter table regenerated."""
    def replace(match):
        scope, tail = match.group(1), match.group(2)
        return (f'<!-- BEGIN PARAMS {scope}{tail} -->\n{table(scope, tail.split())}\n'
                f'<!-- END PARAMS {scope}{tail} -->')

    return MARKER.sub(replace, text)


def main(argv=None):
    """Regenerate (or ``--check``) the tables; return the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--check', action='store_true', help='exit 1 if a table is stale')
    parser.add_argument('documents', nargs='*', metavar='FILE',
                        help='Markdown files (default: README.md and docs/*.md)')
    options = parser.parse_args(argv)
    stale = []
    for path in options.documents or documents():
        if not os.path.exists(path):
            continue
        with open(path, encoding='utf-8') as stream:
            text = stream.read()
        new = render(text)
        if new == text:
            continue
        if options.check:
            stale.append(os.path.relpath(path, ROOT))
        else:
            with open(path, 'w', encoding='utf-8') as stream:
                stream.write(new)
    if stale:
        print(f'parameter tables are stale in {", ".join(stale)}: run '
              'scripts/gen_param_tables.py', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
