"""Tests for elirl_ros.bag.schemas: .msg texts, rosbags' parse and hashes, rosbag2 schema text."""

import json
import os
import runpy
from pathlib import Path

import pytest

from elirl_ros.bag import schemas
from elirl_ros.bag.schemas import Field, SchemaError

ROOT = Path(__file__).resolve().parents[1]
MSG_DIR = ROOT / 'msg_schemas' / 'msg'
SEP = '\n' + '=' * 80 + '\nMSG: '
ELIRL_TYPES = [f'elirl_msgs/msg/{p.stem}' for p in sorted(MSG_DIR.glob('*.msg'))]


def test_msg_texts_are_the_msg_schemas_files():
    """The definitions are read from msg_schemas/ at run time (no embedded copy)."""
    assert ELIRL_TYPES, 'no .msg files found'
    for path in sorted(MSG_DIR.glob('*.msg')):
        assert schemas.get_msg_text(f'elirl_msgs/msg/{path.stem}') == \
            path.read_text(encoding='utf-8'), path.name
    assert set(ELIRL_TYPES) <= set(schemas.known_types())
    assert {'std_msgs/msg/Header', 'builtin_interfaces/msg/Time'} <= set(schemas.known_types())


def test_dependency_texts_are_the_jazzy_files():
    """std_msgs/Header and builtin_interfaces/Time ship as package data, equal to Jazzy's."""
    deps = ROOT / 'elirl_ros' / 'bag' / 'msg_deps'
    for name in ('std_msgs/msg/Header', 'builtin_interfaces/msg/Time'):
        text = (deps / f'{name}.msg').read_text(encoding='utf-8')
        assert schemas.get_msg_text(name) == text
        for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
            jazzy = Path(prefix) / 'share' / f'{name}.msg'
            if prefix and jazzy.is_file():   # the ROS wheels' own file, where installed
                assert jazzy.read_text(encoding='utf-8') == text


def test_setup_installs_the_interfaces():
    """setup.py ships every msg_schemas interface file to share/elirl_ros/interfaces/elirl_msgs."""
    setuptools = pytest.importorskip('setuptools')
    seen = {}
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(setuptools, 'setup', lambda **kwargs: seen.update(kwargs))
        mp.chdir(ROOT)
        runpy.run_path(str(ROOT / 'setup.py'))
    data_files = dict(seen['data_files'])
    for sub in ('msg', 'srv', 'action'):
        assert data_files[f'share/elirl_ros/interfaces/elirl_msgs/{sub}'] == \
            sorted(f'msg_schemas/{sub}/{p.name}' for p in (ROOT / 'msg_schemas' / sub).glob('*'))
    deps = seen['package_data']['elirl_ros.bag']
    assert sorted(str(p.relative_to(ROOT / 'elirl_ros' / 'bag'))
                  for g in deps for p in (ROOT / 'elirl_ros' / 'bag').glob(g)) == \
        ['msg_deps/builtin_interfaces/msg/Time.msg', 'msg_deps/std_msgs/msg/Header.msg']
    share = ROOT / 'install' / 'elirl_ros' / 'share' / 'elirl_ros' / 'interfaces' / 'elirl_msgs'
    if not share.is_dir():
        pytest.skip('elirl_ros not built (no install/elirl_ros/share/elirl_ros/interfaces)')
    for sub in ('msg', 'srv', 'action'):
        src = sorted(p.name for p in (ROOT / 'msg_schemas' / sub).glob(f'*.{sub}'))
        assert src and sorted(p.name for p in (share / sub).glob(f'*.{sub}')) == src
        for name in src:
            assert (share / sub / name).read_bytes() == \
                (ROOT / 'msg_schemas' / sub / name).read_bytes()


def test_installed_interfaces_found_without_source_tree(tmp_path, monkeypatch):
    """An install without the source tree reads share/elirl_ros/interfaces (ament_index)."""
    share = tmp_path / 'share'
    (share / 'ament_index' / 'resource_index' / 'packages').mkdir(parents=True)
    (share / 'ament_index' / 'resource_index' / 'packages' / 'elirl_ros').write_text('')
    msg_dir = share / 'elirl_ros' / 'interfaces' / 'elirl_msgs' / 'msg'
    msg_dir.mkdir(parents=True)
    (msg_dir / 'GroupProjection.msg').write_text('# installed copy\nstring group_id\n')
    monkeypatch.setattr(schemas, '_SOURCE_ROOT', tmp_path / 'no-source-tree')
    monkeypatch.setattr(schemas, '_TEXTS', {})
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path))
    assert schemas.get_msg_text('elirl_msgs/msg/GroupProjection') == \
        '# installed copy\nstring group_id\n'
    assert 'elirl_msgs/msg/GroupProjection' in schemas.known_types()
    # The dependency texts come with the Python package itself.
    assert schemas.get_msg_text('std_msgs/msg/Header').startswith('# Standard metadata')
    with pytest.raises(SchemaError, match="no message definition for 'elirl_msgs/msg/TaskReward'"):
        schemas.get_msg_text('elirl_msgs/msg/TaskReward')


def test_known_jazzy_hashes():
    # Values rosidl writes into share/std_msgs/msg/Header.json (Jazzy).
    assert schemas.type_hash('std_msgs/msg/Header') == \
        'RIHS01_f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01'
    assert schemas.type_hash('builtin_interfaces/msg/Time') == \
        'RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197'


@pytest.mark.parametrize('type_name', ELIRL_TYPES)
def test_hash_matches_rosbags(type_name):
    rosbags_typesys = pytest.importorskip('rosbags.typesys')
    store = rosbags_typesys.get_typestore(rosbags_typesys.Stores.ROS2_JAZZY)
    for t in ELIRL_TYPES:
        store.register(rosbags_typesys.get_types_from_msg(schemas.get_msg_text(t), t))
    assert schemas.type_hash(type_name) == store.hash_rihs01(type_name)


@pytest.mark.parametrize('type_name', ELIRL_TYPES)
def test_hash_matches_rosidl_json(type_name):
    """Compare with rosidl's own type description files, when the interfaces are built."""
    name = type_name.split('/')[-1]
    candidates = [ROOT / 'install' / 'elirl_msgs' / 'share' / 'elirl_msgs' / 'msg' /
                  f'{name}.json']
    path = next((p for p in candidates if p.is_file()), None)
    if path is None:
        pytest.skip('elirl_msgs not built (no install/elirl_msgs/share/.../*.json)')
    hashes = {h['type_name']: h['hash_string']
              for h in json.loads(path.read_text())['type_hashes']}
    assert schemas.type_hash(type_name) == hashes[type_name]


def test_schema_text_layout_demonstration():
    text = schemas.schema_text('elirl_msgs/msg/Demonstration')
    demo = (MSG_DIR / 'Demonstration.msg').read_text()
    expected = (demo + SEP + 'std_msgs/Header\n' + schemas.get_msg_text('std_msgs/msg/Header')
                + SEP + 'builtin_interfaces/Time\n'
                + schemas.get_msg_text('builtin_interfaces/msg/Time'))
    assert text == expected


def test_schema_text_layout_knowledge_base_sorted_depth_first():
    text = schemas.schema_text('elirl_msgs/msg/KnowledgeBase')
    kb = (MSG_DIR / 'KnowledgeBase.msg').read_text()
    # Dependencies in sorted order (elirl_msgs/... < std_msgs/...), each followed
    # by its own dependencies; every type emitted once.
    expected = (kb + SEP + 'elirl_msgs/GroupProjection\n'
                + (MSG_DIR / 'GroupProjection.msg').read_text()
                + SEP + 'std_msgs/Header\n' + schemas.get_msg_text('std_msgs/msg/Header')
                + SEP + 'builtin_interfaces/Time\n'
                + schemas.get_msg_text('builtin_interfaces/msg/Time'))
    assert text == expected
    assert text.count('MSG: ') == 3


def test_schema_text_no_dependencies():
    assert schemas.schema_text('elirl_msgs/msg/GroupProjection') == \
        (MSG_DIR / 'GroupProjection.msg').read_text()


def test_parse_fields_and_constants():
    spec = schemas.get_spec('elirl_msgs/msg/TaskDescription')
    names = [f.name for f in spec.fields]
    assert names[:4] == ['header', 'task_id', 'group_id', 'kind']
    assert spec.fields[0] == Field('header', 'std_msgs/msg/Header')
    byname = {f.name: f for f in spec.fields}
    assert byname['features'] == Field('features', 'float64', 0, 'sequence', 0)
    assert byname['horizon'] == Field('horizon', 'uint32')
    assert ('uint8', 'KIND_DISCRETE', 0) in spec.constants
    assert ('uint8', 'KIND_CONTINUOUS', 1) in spec.constants


def test_parse_array_forms_and_defaults():
    text = ('int32[3] fixed\nfloat64[<=4] bounded\nstring<=5 name\nstring<=5[] names\n'
            'Other nested  # same package\nuint8 X=3\nstring S = "a # b"\n'
            'int32 with_default 7\n')
    spec = schemas.parse_msg('pkg/Thing', text)
    assert spec.type_name == 'pkg/msg/Thing'
    assert spec.fields == (
        Field('fixed', 'int32', 0, 'fixed', 3),
        Field('bounded', 'float64', 0, 'bounded', 4),
        Field('name', 'string', 5),
        Field('names', 'string', 5, 'sequence', 0),
        Field('nested', 'pkg/msg/Other'),
        Field('with_default', 'int32'),
    )
    assert spec.constants == (('uint8', 'X', 3), ('string', 'S', 'a # b'))


def test_parse_errors():
    # rosbags' parser rejects them; the error names the type and the text it stopped at.
    with pytest.raises(SchemaError, match=r'pkg/msg/T: cannot parse .* float64$'):
        schemas.parse_msg('pkg/msg/T', 'float64\n')
    with pytest.raises(SchemaError, match=r'cannot parse .*float64\[x\] a'):
        schemas.parse_msg('pkg/msg/T', 'float64[x] a\n')
    with pytest.raises(SchemaError, match=r'cannot parse .*int32<=3 a'):
        schemas.parse_msg('pkg/msg/T', 'int32<=3 a\n')
    with pytest.raises(SchemaError, match='already present with different definition'):
        schemas.register_msg('std_msgs/msg/Header', 'uint8 other\n')


def test_type_name_errors():
    assert schemas.normalize_type_name('std_msgs/Header') == 'std_msgs/msg/Header'
    with pytest.raises(SchemaError, match="type name must look like 'pkg/msg/Type'"):
        schemas.normalize_type_name('Header')
    with pytest.raises(SchemaError, match='no message definition for'):
        schemas.get_msg_text('nope_msgs/msg/Missing')


def test_ament_lookup(tmp_path, monkeypatch):
    share = tmp_path / 'share' / 'demo_msgs' / 'msg'
    share.mkdir(parents=True)
    (share / 'Point.msg').write_text('float64 x\nfloat64 y\n')
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path))
    assert schemas.get_msg_text('demo_msgs/msg/Point') == 'float64 x\nfloat64 y\n'
    assert schemas.type_hash('demo_msgs/msg/Point').startswith('RIHS01_')


def test_share_dirs_without_ament_prefix_path(monkeypatch):
    """ament_index raises OSError when AMENT_PREFIX_PATH is unset: no ROS env is no error."""
    monkeypatch.delenv('AMENT_PREFIX_PATH', raising=False)
    assert isinstance(schemas._share_dirs(), list)
    path = MSG_DIR / 'Demonstration.msg'
    assert schemas.get_msg_text('elirl_msgs/msg/Demonstration') == path.read_text()


def _plain_env():
    """Return the environment of a plain Python: no tools/env.sh, no ROS variables."""
    drop = ('AMENT_PREFIX_PATH', 'CMAKE_PREFIX_PATH', 'PYTHONPATH', 'LD_LIBRARY_PATH',
            'ROS_DISTRO', 'ROS_VERSION', 'COLCON_PREFIX_PATH')
    env = {k: v for k, v in os.environ.items() if k not in drop}
    env['OPENBLAS_NUM_THREADS'] = '1'
    return env


@pytest.mark.parametrize('bag', ['navigation_sample.mcap', 'objectworld_sample.mcap',
                                 'highway_sample.mcap'])
def test_offline_learn_works_with_plain_python(bag):
    """Issue 24: `python -m elirl_ros.bag learn` died in schemas with OSError without ROS."""
    import subprocess
    import sys
    env = _plain_env()
    assert 'AMENT_PREFIX_PATH' not in env
    proc = subprocess.run([sys.executable, '-m', 'elirl_ros.bag', 'learn',
                           str(ROOT / 'bags' / bag)], cwd=str(ROOT), env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert 'AMENT_PREFIX_PATH' not in proc.stderr and 'Traceback' not in proc.stderr
    assert ' yes ' in proc.stdout           # the learned tasks' table
