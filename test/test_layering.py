"""
Layering of the elirl_ros package: no import cycle, no upward import.

Every module's imports are parsed (``ast``; every ``import`` statement anywhere
in the module, inside functions and ``TYPE_CHECKING`` blocks too) and mapped to
the package's units: the first component under ``elirl_ros`` (``core``,
``engine``, ``bag``, ... or a top-level module such as ``convert``). The units
are ordered in layers, lowest first:

======  ===========================================  ===================================
layer   units                                        what they are
======  ===========================================  ===================================
0       ``core``, ``interfaces``, ``blas``           the algorithms (numpy/scipy); the
                                                     ROS-free interface table; the BLAS
                                                     thread limit -- none imports another
                                                     elirl_ros unit
1       ``engine``, ``domains``, ``eval``,           the learner engine; benchmark
        ``baselines``, ``plots``                     domains; metrics; MTMLIRL (on core);
                                                     the pictures (matplotlib)
2       ``convert``, ``experiments``                 messages <-> engine records; the
                                                     paper's experiments
3       ``bag``                                      MCAP bags: container, codec, schemas
4       ``offline``                                  offline applications on bags (learn,
                                                     generate, synth; ``python -m
                                                     elirl_ros.bag``)
5       ``node``                                     the ROS 2 node layer (rclpy)
6       ``demo``                                     ``make demo``: everything together
======  ===========================================  ===================================

Rules
-----
* A module may import its own unit and units of LOWER layers only; units of one
  layer do not import each other (so ``engine`` and ``domains`` stay independent).
  ``elirl_ros/__init__.py`` imports nothing.
* Entry points may import upward: the ``__main__`` modules (run with ``python -m``,
  never imported by the package) and the modules listed in :data:`ENTRY_POINTS`
  (kept for an older ``python -m`` name), each with the reason.
* No cycle among the imports executed at import time (module level, outside
  ``TYPE_CHECKING``; imports inside functions run later, on use).
* Every unit is placed: a new unit fails this test until it is added to
  :data:`LAYERS` (and the table above).
"""

import ast
import os
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = 'elirl_ros'

LAYERS = {
    'core': 0, 'interfaces': 0, 'blas': 0,
    'engine': 1, 'domains': 1, 'eval': 1, 'baselines': 1, 'plots': 1,
    'convert': 2, 'experiments': 2,
    'bag': 3,
    'offline': 4,
    'node': 5,
    'demo': 6,
}

#: Modules besides ``__main__`` that may import upward, and why.
ENTRY_POINTS = {
    'elirl_ros.bag.generate': '``python -m elirl_ros.bag.generate`` (documented before the '
                              'generator moved to elirl_ros.offline.generate); re-exports it',
}


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix('').parts)
    if parts[-1] == '__init__':
        parts = parts[:-1]
    return '.'.join(parts)


def _is_type_checking(node) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == 'TYPE_CHECKING') or \
        (isinstance(test, ast.Attribute) and test.attr == 'TYPE_CHECKING')


def imports(path: Path, name: str, modules):
    """
    Yield ``(target module, line, at_import_time)`` for every elirl_ros import in ``path``.

    ``from pkg import x`` targets ``pkg.x`` when that is a module, else ``pkg``.
    """
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == '__init__.py'

    def visit(node, top):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                yield from visit(child, False)
            elif isinstance(child, ast.If) and _is_type_checking(child):
                yield from visit(child, False)
            elif isinstance(child, ast.Import):
                for alias in child.names:
                    if alias.name.split('.')[0] == PACKAGE:
                        yield alias.name, child.lineno, top
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    base = name.split('.') if is_pkg else name.split('.')[:-1]
                    base = base[:len(base) - (child.level - 1)]
                    mod = '.'.join(base + ([child.module] if child.module else []))
                else:
                    mod = child.module or ''
                if mod.split('.')[0] != PACKAGE:
                    continue
                for alias in child.names:
                    sub = f'{mod}.{alias.name}'
                    yield (sub if sub in modules else mod), child.lineno, top
            else:
                yield from visit(child, top)

    yield from visit(tree, True)


def unit(module: str) -> str:
    parts = module.split('.')
    return parts[1] if len(parts) > 1 else ''


def check(root: Path):
    """Return (violations, cycles) for the package under ``root / PACKAGE``."""
    files = sorted((root / PACKAGE).rglob('*.py'))
    modules = {module_name(p, root): p for p in files}
    violations, graph = [], defaultdict(set)
    for name, path in modules.items():
        src = unit(name)
        entry = name.endswith('.__main__') or name in ENTRY_POINTS
        for target, line, top in imports(path, name, modules):
            dst = unit(target)
            where = f'{path.relative_to(root)}:{line}: {name} imports {target}'
            if src == '':
                violations.append(f'{where} (the package __init__ imports nothing)')
            elif src not in LAYERS:
                violations.append(f'{where}: unit {src!r} has no layer in LAYERS')
            elif dst and dst not in LAYERS:
                violations.append(f'{where}: unit {dst!r} has no layer in LAYERS')
            elif dst and dst != src and LAYERS[dst] >= LAYERS[src] and not entry:
                violations.append(f'{where}: layer {LAYERS[src]} ({src}) may not import '
                                  f'layer {LAYERS[dst]} ({dst})')
            if top and target in modules and target != name:
                graph[name].add(target)
    cycles, state = [], {}

    def dfs(node, stack):
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                dfs(nxt, stack)
        stack.pop()
        state[node] = 2

    for node in sorted(modules):
        if node not in state:
            dfs(node, [])
    return violations, cycles


def test_no_upward_import_and_no_cycle():
    violations, cycles = check(ROOT)
    assert not violations, 'upward or unplaced imports:\n' + '\n'.join(violations)
    assert not cycles, 'import cycles:\n' + '\n'.join(' -> '.join(c) for c in cycles)


def test_every_unit_is_placed():
    units = {p.stem if p.is_file() else p.name for p in (ROOT / PACKAGE).iterdir()
             if (p.is_file() and p.suffix == '.py' and p.stem != '__init__')
             or (p.is_dir() and (p / '__init__.py').exists())}
    assert units <= set(LAYERS), f'units without a layer: {sorted(units - set(LAYERS))}'
    # ... and the table has no stale entries.
    assert set(LAYERS) <= units, f'LAYERS names missing units: {sorted(set(LAYERS) - units)}'


def test_bag_does_not_import_node():
    for path in sorted((ROOT / PACKAGE / 'bag').rglob('*.py')):
        name = module_name(path, ROOT)
        modules = {module_name(p, ROOT) for p in (ROOT / PACKAGE).rglob('*.py')}
        bad = [t for t, _, _ in imports(path, name, modules) if unit(t) == 'node']
        assert not bad, f'{name} imports {bad}'


def _write(root: Path, files):
    for rel, text in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)


@pytest.mark.parametrize('files, expect', [
    # core importing the engine: upward
    ({'core/a.py': 'from elirl_ros.engine import x\n', 'engine/__init__.py': 'x = 1\n'},
     'layer 0 (core) may not import layer 1 (engine)'),
    # bag importing node inside a function: still upward
    ({'bag/a.py': 'def f():\n    from elirl_ros.node import qos\n',
      'node/__init__.py': '', 'node/qos.py': ''},
     'layer 3 (bag) may not import layer 5 (node)'),
    # two units of one layer
    ({'engine/a.py': 'import elirl_ros.domains.b\n', 'domains/b.py': ''},
     'layer 1 (engine) may not import layer 1 (domains)'),
    # a relative upward import
    ({'bag/a.py': 'from ..offline import b\n', 'offline/b.py': ''},
     'layer 3 (bag) may not import layer 4 (offline)'),
    # an unplaced unit
    ({'extra/a.py': 'from elirl_ros.core import a\n', 'core/a.py': ''},
     "unit 'extra' has no layer"),
])
def test_checker_finds_violations(tmp_path, files, expect):
    pkg = tmp_path / PACKAGE
    _write(pkg, {'__init__.py': '', 'core/__init__.py': '', 'engine/__init__.py': '',
                 'bag/__init__.py': '', 'domains/__init__.py': '', 'offline/__init__.py': '',
                 'extra/__init__.py': '', **files})
    violations, _ = check(tmp_path)
    assert any(expect in v for v in violations), violations


def test_checker_allows_entry_points_and_finds_cycles(tmp_path):
    pkg = tmp_path / PACKAGE
    _write(pkg, {
        '__init__.py': '', 'bag/__init__.py': '', 'offline/__init__.py': '',
        'bag/__main__.py': 'from elirl_ros.offline import cli\n', 'offline/cli.py': '',
        'engine/__init__.py': 'from elirl_ros.engine import a\n',
        'engine/a.py': 'from elirl_ros.engine.b import y\n',
        'engine/b.py': ('import typing\nif typing.TYPE_CHECKING:\n'
                        '    from elirl_ros.engine import a\n'
                        'from elirl_ros.engine.c import z\n'),
        'engine/c.py': 'def f():\n    from elirl_ros.engine import a\n'
                       'from elirl_ros.engine import b\n',
    })
    violations, cycles = check(tmp_path)
    assert violations == []
    # a -> b -> c -> b is a cycle at import time; the TYPE_CHECKING and
    # function-level imports of a are not.
    assert [c for c in cycles] == [['elirl_ros.engine.b', 'elirl_ros.engine.c',
                                    'elirl_ros.engine.b']]


def test_layer_table_in_docstring_matches():
    doc = __doc__
    for name in LAYERS:
        assert f'``{name}``' in doc, name
    assert os.path.basename(__file__) == 'test_layering.py'
