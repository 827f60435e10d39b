#!/usr/bin/env python3
"""
Write the parameter tables of docs/nodes.md from the one schema (forcectl_ros.base.params).

Each table sits between ``<!-- BEGIN PARAMS <node> -->`` and ``<!-- END PARAMS <node> -->``
and is replaced in place.  ``--check`` only compares and exits 1 if a table is stale
(the test suite runs it, so the document never drifts from the schema).

Usage: ``python scripts/gen_param_tables.py [--check] [docs/nodes.md]``
"""

import argparse
import os
import re
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

from forcectl_ros.base.params import CONTROLLER, DESIGN, PLANT, specs_for  # noqa: E402

DEFAULT_DOC = os.path.join(os.path.dirname(HERE), 'docs', 'nodes.md')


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
    return f'`{value:g}`' if isinstance(value, float) else f'`{value}`'


def _cell(text):
    return text.replace('|', '\\|')


def table(scope):
    """
    Return the Markdown table of one node's parameters.

    Columns: name, type, default, rule, when it can change (``start only`` for the
    node's read-only keys, else ``live``), description.
    """
    read_only = _read_only_sets()[scope]
    lines = ['| Parameter | Type | Default | Rule | Change | Description |',
             '|---|---|---|---|---|---|']
    for name, spec in specs_for(scope).items():
        change = 'start only' if name in read_only else 'live'
        rule = spec.rule_text()
        if name == 'force_sign':
            rule = '+1 or -1'
        elif rule.startswith('a '):
            rule = 'any ' + rule[2:]
        lines.append(f'| `{name}` | {spec.type.__name__} | {_value(spec.default)} | '
                     f'{_cell(rule)} | {change} | {_cell(spec.description)} |')
    return '\n'.join(lines)


def render(text):
    """Return ``text`` with every parameter table regenerated."""
    def replace(match):
        scope = match.group(1)
        return (f'<!-- BEGIN PARAMS {scope} -->\n{table(scope)}\n'
                f'<!-- END PARAMS {scope} -->')

    return re.sub(r'<!-- BEGIN PARAMS (\w+) -->.*?<!-- END PARAMS \1 -->', replace, text,
                  flags=re.S)


def main(argv=None):
    """Regenerate (or ``--check``) the tables; return the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--check', action='store_true', help='exit 1 if a table is stale')
    parser.add_argument('document', nargs='?', default=DEFAULT_DOC)
    options = parser.parse_args(argv)
    with open(options.document, encoding='utf-8') as stream:
        text = stream.read()
    new = render(text)
    if options.check:
        if new != text:
            print(f'{options.document}: parameter tables are stale; run '
                  'scripts/gen_param_tables.py', file=sys.stderr)
            return 1
        return 0
    if new != text:
        with open(options.document, 'w', encoding='utf-8') as stream:
            stream.write(new)
    return 0


if __name__ == '__main__':
    sys.exit(main())
