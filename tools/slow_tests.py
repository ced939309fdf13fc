#!/usr/bin/env python3
"""
Write ``test/slow_tests.txt``: the tests measured at >= SLOW_S seconds.

``make test-fast`` leaves out the tests marked ``slow``; ``test/conftest.py`` marks
every test this file lists (besides those marked ``slow`` in the code), so what is
slow is decided by measurement, not by guess. The durations are setup + call +
teardown of each test, read from pytest JUnit reports (``--junitxml``; the test's
``time``). A test that carries a module fixture's set-up is slow; once it is left
out, the next test of the module carries the fixture: so a second measurement of
``make test-fast`` (``--junitxml``) is merged in with ``--merge`` until nothing new
is slow.

    python tools/slow_tests.py log/ci-junit.xml              # from a full run
    python tools/slow_tests.py --merge log/fast-junit.xml    # add what test-fast found
"""

import argparse
import os
import sys
import xml.etree.ElementTree as ET

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, 'test', 'slow_tests.txt')
#: A test that takes at least this long (setup + call + teardown) is slow.
SLOW_S = 1.0
HEADER = ('# Tests measured at >= {:g} s (setup + call + teardown) on a 2-core machine;\n'
          '# test/conftest.py marks them slow, so `make test-fast` leaves them out.\n'
          '# Regenerate with tools/slow_tests.py (see its docstring). nodeid<TAB>seconds\n')


def nodeid(classname, name):
    """Return the pytest node id of a JUnit testcase (classname ``test.test_x[.TestClass]``)."""
    parts = classname.split('.')
    for i in range(len(parts), 0, -1):
        path = '/'.join(parts[:i]) + '.py'
        if os.path.exists(os.path.join(ROOT, path)):
            return '::'.join([path] + parts[i:] + [name])
    raise ValueError(f'no test file for JUnit classname {classname!r}')


def read_junit(path):
    """``{nodeid: seconds}`` of every testcase in a JUnit report."""
    out = {}
    for case in ET.parse(path).getroot().iter('testcase'):
        if case.get('classname'):     # '' for a module skipped at collection
            out[nodeid(case.get('classname'), case.get('name'))] = float(case.get('time', 0))
    return out


def read_list(path=OUT):
    """``{nodeid: seconds}`` of ``test/slow_tests.txt`` (empty when it does not exist)."""
    out = {}
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                if line.strip() and not line.startswith('#'):
                    node, seconds = line.rstrip('\n').split('\t')
                    out[node] = float(seconds)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('reports', nargs='+', help='pytest JUnit XML reports')
    p.add_argument('--merge', action='store_true',
                   help='keep the tests already listed (the longest time of each)')
    p.add_argument('--out', default=OUT)
    args = p.parse_args(argv)
    slow = read_list(args.out) if args.merge else {}
    for report in args.reports:
        for node, seconds in read_junit(report).items():
            if seconds >= SLOW_S:
                slow[node] = max(seconds, slow.get(node, 0.0))
    with open(args.out, 'w') as f:
        f.write(HEADER.format(SLOW_S))
        for node in sorted(slow):
            f.write(f'{node}\t{slow[node]:.1f}\n')
    print(f'{args.out}: {len(slow)} slow tests, {sum(slow.values()):.0f} s')
    return 0


if __name__ == '__main__':
    sys.exit(main())
