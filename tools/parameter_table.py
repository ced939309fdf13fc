#!/usr/bin/env python3
"""
Write the documentation's parameter table from the one parameter table.

The table (``## The parameter table`` in ``docs/parameters.md``) is
:func:`elirl_ros.engine.parameters.markdown_table`; a new row in
``elirl_ros/engine/parameters.py`` reaches the docs by running this tool, and
``test/test_parameters.py`` fails until it has run (it reads the page's table
with :func:`readme_table`).

    python tools/parameter_table.py            # rewrite docs/parameters.md's table
    python tools/parameter_table.py --check    # exit 1 if it differs
"""

import argparse
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAGE = os.path.join(ROOT, 'docs', 'parameters.md')
HEADING = '\n## The parameter table\n'


def table_span(text):
    """Return ``(start, end)``: the character span of the table under :data:`HEADING`."""
    at = text.index(HEADING)
    start = text.index('\n| name |', at) + 1
    end = start
    while end < len(text) and text.startswith('|', end):
        end = text.index('\n', end) + 1
    return start, end


def readme_table(text):
    """Return the parameter table of page text ``text`` (its lines, each ending in a newline)."""
    start, end = table_span(text)
    return text[start:end]


def main(argv=None):
    """Rewrite (or with ``--check`` compare) the page's parameter table; return the status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    parser.add_argument('--check', action='store_true', help='exit 1 if the page differs')
    args = parser.parse_args(argv)
    sys.path.insert(0, ROOT)
    from elirl_ros.engine.parameters import markdown_table

    with open(PAGE, encoding='utf-8') as f:
        text = f.read()
    start, end = table_span(text)
    new = markdown_table()
    if text[start:end] == new:
        return 0
    if args.check:
        print('docs/parameters.md: the parameter table differs from markdown_table(); run '
              'python tools/parameter_table.py', file=sys.stderr)
        return 1
    with open(PAGE, 'w', encoding='utf-8') as f:
        f.write(text[:start] + new + text[end:])
    print('docs/parameters.md: parameter table rewritten')
    return 0


if __name__ == '__main__':
    sys.exit(main())
