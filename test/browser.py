"""
A real headless browser for tests: Chromium's ``--dump-dom`` (no driver needed).

``make test`` installs Chromium when it is missing (``scripts/install_chromium.sh``) and
sets ``FORCECTL_REQUIRE_BROWSER=1``, so there, and wherever ``CI`` is set, a missing
browser fails the test; a bare ``pytest`` on a machine without it skips, naming the fix.
"""

import os
import shutil
import subprocess
import tempfile
from html.parser import HTMLParser
from pathlib import Path

import pytest

__all__ = ['BROWSERS', 'chromium', 'dump_dom', 'element_texts']

BROWSERS = ('chromium', 'chromium-browser', 'google-chrome')
"""Executable names tried, in order."""

_FLAGS = ('--headless', '--no-sandbox', '--disable-gpu', '--disable-background-networking',
          '--disable-component-update', '--disable-sync', '--no-first-run')


def chromium():
    """Return the browser executable, or fail (CI, make test) / skip (elsewhere) without one."""
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    message = ('no headless browser (' + ', '.join(BROWSERS) + '): run `make test`, which '
               "installs Debian's chromium, or scripts/install_chromium.sh")
    if os.environ.get('CI') or os.environ.get('FORCECTL_REQUIRE_BROWSER') == '1':
        pytest.fail(message)
    pytest.skip(message)


def dump_dom(path, *, timeout=60.0):
    """
    Load a local HTML file in headless Chromium and return the DOM it built, serialised.

    Parameters
    ----------
    path : str or Path
        The page.
    timeout : float
        Seconds before the browser is killed (the test fails).
    """
    url = Path(path).resolve().as_uri()
    with tempfile.TemporaryDirectory(prefix='forcectl-chromium-') as profile:
        completed = subprocess.run(
            [chromium(), *_FLAGS, f'--user-data-dir={profile}', '--dump-dom', url],
            capture_output=True, text=True, timeout=timeout, check=False)
    assert completed.returncode == 0, completed.stderr[-2000:]
    assert '<html' in completed.stdout, completed.stderr[-2000:]
    return completed.stdout


class _Texts(HTMLParser):
    def __init__(self, tags):
        super().__init__(convert_charrefs=True)
        self.tags = set(tags)
        self.open = []        # (tag, parts) of the elements being collected
        self.found = []

    def handle_starttag(self, tag, attrs):
        if tag in self.tags:
            self.open.append((tag, []))

    def handle_endtag(self, tag):
        if tag in self.tags and self.open and self.open[-1][0] == tag:
            name, parts = self.open.pop()
            self.found.append((name, ' '.join(''.join(parts).split())))
            if self.open:  # a nested element's text belongs to its parents too
                self.open[-1][1].extend(parts)

    def handle_data(self, data):
        if self.open:
            self.open[-1][1].append(data)


def element_texts(dom, tags=('p', 'li', 'td', 'th', 'h3', 'h4')):
    """Return ``[(tag, text)]`` of the elements of ``dom``, whitespace collapsed."""
    parser = _Texts(tags)
    parser.feed(dom)
    parser.close()
    return parser.found
