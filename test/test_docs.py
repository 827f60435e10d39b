"""
The README is a small front page; the docs are linked, fresh and describe the software.

Checks the README's size and its first commands, that every relative link (and anchor) in the
README and ``docs/*.md`` resolves, that every page in ``docs/`` is reachable from the README,
that the parameter tables are the schema's, and that no document cites a work item.
"""

import glob
import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
README = os.path.join(ROOT, 'README.md')
DOCS = sorted(glob.glob(os.path.join(ROOT, 'docs', '*.md')))
README_MAX_BYTES = 15 * 1024
LINK = re.compile(r'(?<!!)\[[^\]]*\]\(([^)\s]+)\)')
WORK_ITEM = re.compile(r'\bissues?[ -]#?\d+|\bwork items?\b|\(issue\)', re.I)


def _read(path):
    with open(path, encoding='utf-8') as stream:
        return stream.read()


def _prose(text):
    """Return the lines of a Markdown text outside fenced code blocks."""
    lines, fenced = [], False
    for line in text.splitlines():
        if line.lstrip().startswith('```'):
            fenced = not fenced
            continue
        if not fenced:
            lines.append(line)
    return lines


def slugs(text):
    """Return the anchors GitHub gives the headings of a Markdown text."""
    seen, anchors = {}, set()
    for line in _prose(text):
        match = re.match(r'#{1,6} +(.*?) *#*$', line)
        if not match:
            continue
        slug = re.sub(r'[^\w\- ]', '', match.group(1).lower()).replace(' ', '-')
        count = seen.get(slug, 0)
        seen[slug] = count + 1
        anchors.add(slug if count == 0 else f'{slug}-{count}')
    return anchors


def broken_links(path, text=None):
    """Return the relative links of a Markdown file whose target or anchor does not exist."""
    text = _read(path) if text is None else text
    broken = []
    for line in _prose(text):
        for target in LINK.findall(re.sub(r'`[^`]*`', '', line)):
            if re.match(r'[a-z]+:', target):
                continue
            name, _, anchor = target.partition('#')
            if not name:
                if anchor not in slugs(text):
                    broken.append(target)
                continue
            resolved = os.path.normpath(os.path.join(os.path.dirname(path), name))
            if not os.path.exists(resolved):
                broken.append(target)
            elif anchor and resolved.endswith('.md') and anchor not in slugs(_read(resolved)):
                broken.append(target)
    return broken


def test_readme_starts_with_the_two_commands():
    text = _read(README)
    first_block = text.split('```bash', 1)[1].split('```', 1)[0]
    assert first_block.strip().splitlines()[0].startswith('make demo')
    assert first_block.strip().splitlines()[1].startswith('make test')


def test_readme_is_a_front_page_of_at_most_15_kb():
    size = os.path.getsize(README)
    assert size <= README_MAX_BYTES, f'README.md is {size} bytes: move reference to docs/'
    for heading in ('## Two commands', '## Nodes, topics and services', '## Documentation'):
        assert heading in _read(README), heading


@pytest.mark.parametrize('path', [README] + DOCS, ids=lambda p: os.path.relpath(p, ROOT))
def test_every_relative_link_resolves(path):
    assert broken_links(path) == []


@pytest.mark.parametrize('path', DOCS, ids=lambda p: os.path.relpath(p, ROOT))
def test_every_docs_page_is_linked_from_the_readme(path):
    target = os.path.relpath(path, ROOT)
    assert f']({target})' in _read(README) or f']({target}#' in _read(README), \
        f'{target} is not in the README (add a row to its Documentation table)'


def test_the_link_checker_finds_broken_files_and_anchors():
    text = ('# Title\n## A `code` heading\n[ok](#title) [ok](#a-code-heading) '
            '[ok](docs/nodes.md#force_controller) [web](https://example.org/x)\n'
            '[bad](docs/missing.md) [bad](#nowhere) [bad](docs/nodes.md#nowhere)\n'
            '```\n[in code](nowhere.md)\n```\n')
    assert broken_links(README, text) == ['docs/missing.md', '#nowhere', 'docs/nodes.md#nowhere']


def _node_interfaces():
    """Return ``{node name: {topic or service name}}`` created in ``forcectl_ros/nodes/``."""
    found = {}
    for path in sorted(glob.glob(os.path.join(ROOT, 'forcectl_ros', 'nodes', '*.py'))):
        source = _read(path)
        node = re.search(r"^NODE_NAME = '(\w+)'", source, re.M)
        names = re.findall(r"create_(?:service|publisher|subscription)\([^']*?'([~/\w]+)'",
                           source, re.S)
        if names:
            found.setdefault(node.group(1) if node else '', set()).update(names)
    return found


def test_the_readme_table_names_every_topic_and_service_of_every_node():
    interfaces = _node_interfaces()
    assert {'wrench', 'cmd_vel', '~/enable', '~/state'} <= interfaces['force_controller']
    assert '~/design' in interfaces['force_design']
    rows = {re.match(r'\| `(\w+)`', line).group(1): line for line in _read(README).splitlines()
            if re.match(r'\| `\w+`.*\|.*\|.*\|', line)}
    nodes_md = _read(os.path.join(ROOT, 'docs', 'nodes.md'))
    missing = []
    for node, names in sorted(interfaces.items()):
        row = rows.get(node, '') if node else _read(README)
        missing += [f'{node}: {name}' for name in sorted(names)
                    if f'`{name}`' not in row or f'`{name}`' not in nodes_md]
    assert missing == [], 'add them to the node table of the README and to docs/nodes.md'


def _console_examples(text):
    """Yield ``(arguments, shown lines)`` of each ``$ .venv/bin/forcectl ...`` example."""
    for block in re.findall(r'```console\n(.*?)```', text, re.S):
        for command in re.split(r'^\$ ', block, flags=re.M)[1:]:
            first, _, shown = command.partition('\n')
            if first.startswith('.venv/bin/forcectl '):
                yield first.split()[1:], [line for line in shown.splitlines() if line != '...']


def test_the_forcectl_output_shown_in_the_readme_is_what_forcectl_prints():
    examples = list(_console_examples(_read(README)))
    assert [arguments[0] for arguments, _ in examples] == ['analyze', 'design']
    forcectl = os.path.join(os.path.dirname(sys.executable), 'forcectl')
    for arguments, shown in examples:
        run = subprocess.run([forcectl, *arguments], capture_output=True, text=True, cwd=ROOT,
                             timeout=120)
        assert run.returncode == 0, run.stderr
        printed = run.stdout.splitlines()
        assert [line for line in shown if line not in printed] == [], arguments


def test_parameter_tables_are_generated_from_the_schema():
    script = os.path.join(ROOT, 'scripts', 'gen_param_tables.py')
    check = subprocess.run([sys.executable, script, '--check'], capture_output=True, text=True)
    assert check.returncode == 0, check.stderr


@pytest.mark.parametrize('path', [README] + DOCS + sorted(
    glob.glob(os.path.join(ROOT, 'forcectl_ros', '**', '*.py'), recursive=True)),
    ids=lambda p: os.path.relpath(p, ROOT))
def test_documents_describe_the_software_not_work_items(path):
    hits = [line.strip() for line in _read(path).splitlines() if WORK_ITEM.search(line)]
    assert hits == []


def test_ci_runs_the_readme_test_command():
    script = _read(os.path.join(ROOT, '.ci', 'run'))
    assert 'make test' in script.split('\n', 3)[-1]
