"""Tests for elirl_ros.bag.cdr: checked input, rosbags' CDR, and rclpy's bytes when present."""

from pathlib import Path

import numpy as np
import pytest

from elirl_ros.bag import cdr, schemas
from elirl_ros.bag.cdr import CdrError

ROOT = Path(__file__).resolve().parents[1]
ELIRL_TYPES = [f'elirl_msgs/msg/{p.stem}'
               for p in sorted((ROOT / 'msg_schemas/msg').glob('*.msg'))]


def _header(sec=3, nanosec=4, frame_id='map'):
    return {'stamp': {'sec': sec, 'nanosec': nanosec}, 'frame_id': frame_id}


def sample_messages(rng):
    """One populated dict per elirl_msgs type (used by the bag tests too)."""
    s, a, d = 4, 2, 3
    return {
        'elirl_msgs/msg/TaskDescription': {
            'header': _header(), 'task_id': 'task-α', 'group_id': '', 'kind': 0,
            'num_states': s, 'num_actions': a, 'feature_dim': d,
            'features': rng.normal(size=s * d),
            'transition_rows': np.arange(s * a, dtype=np.uint32),
            'transition_cols': rng.integers(0, s, size=s * a).astype(np.uint32),
            'transition_probs': np.ones(s * a), 'discount': 0.9, 'horizon': 0,
            'state_dim': 0, 'action_dim': 0, 'dynamics': '', 'dynamics_params': [],
            'feature_family': '', 'feature_params': [], 'grid_width': 2, 'grid_height': 2,
            'grid_resolution': 0.5, 'grid_origin_x': -1.0, 'grid_origin_y': 2.5,
            'feature_names': ['outer0_d1', 'né_d2', 'bias']},
        'elirl_msgs/msg/Demonstration': {
            'header': _header(-1, 999999999, ''), 'task_id': 't', 'kind': 1,
            'states': [], 'actions': [], 'state_dim': 2, 'action_dim': 1,
            'state_sequence': rng.normal(size=6), 'action_sequence': rng.normal(size=3)},
        'elirl_msgs/msg/TaskReward': {
            'header': _header(), 'task_id': 'x', 'group_id': 'g', 'theta': rng.normal(size=d),
            'code': [0.0, 1.5], 'alpha': rng.normal(size=d), 'num_demonstrations': 7,
            'version': 2**40, 'converged': True, 'nll': 12.5},
        'elirl_msgs/msg/GroupProjection': {
            'group_id': 'g', 'rows': 2, 'cols': 2, 'data': [1.0, 2.0, 3.0, 4.0]},
        'elirl_msgs/msg/KnowledgeBase': {
            'header': _header(), 'rows': 2, 'cols': 1, 'basis': [0.5, -0.5],
            'task_ids': ['a', 'bb', ''], 'codes': [1.0, 2.0, 3.0], 'num_tasks_trained': 3,
            'version': 9,
            'projections': [{'group_id': 'g1', 'rows': 1, 'cols': 2, 'data': [1.0, 0.0]},
                            {'group_id': 'g2', 'rows': 0, 'cols': 2, 'data': []}]},
        'elirl_msgs/msg/TaskFit': {
            'header': _header(), 'task_id': 'f', 'group_id': 'g',
            'base_learner': 'MaxEntIRL(hessian=covariance)', 'alpha': rng.normal(size=d),
            'hessian': np.eye(d).reshape(-1), 'num_demonstrations': 3, 'nll': 4.25,
            'converged': False, 'fitter_id': '/robot1/elirl_fitter', 'task_digest': 'ab' * 32},
        'elirl_msgs/msg/Rejection': {
            'header': _header(), 'source': 1, 'task_id': 'r',
            'source_header': _header(-1, 999999999, 'frame0'), 'reason': 'group_dim_mismatch',
            'message': "task 'r' has feature_dim=72 but group '' has feature_dim=21"},
    }


def _assert_same(value, expected):
    if isinstance(expected, dict):
        for k, v in expected.items():
            _assert_same(getattr(value, k), v)
    elif isinstance(expected, list) and expected and isinstance(expected[0], (dict, str)):
        assert len(value) == len(expected)
        for x, y in zip(value, expected):
            _assert_same(x, y)
    elif isinstance(expected, (list, np.ndarray)):
        np.testing.assert_array_equal(np.asarray(value), np.asarray(expected))
    else:
        assert value == expected


@pytest.mark.parametrize('type_name', ELIRL_TYPES)
def test_round_trip(type_name):
    msg = sample_messages(np.random.default_rng(0))[type_name]
    data = cdr.serialize(msg, type_name)
    assert data[:4] == cdr.CDR_LE_HEADER
    back = cdr.deserialize(data, type_name)
    assert back.__msgtype__ == type_name
    _assert_same(back, msg)
    assert cdr.serialize(back, type_name) == data  # decoded objects re-encode identically


def _rosbags_store():
    typesys = pytest.importorskip('rosbags.typesys')
    store = typesys.get_typestore(typesys.Stores.ROS2_JAZZY)
    for t in ELIRL_TYPES:
        store.register(typesys.get_types_from_msg(schemas.get_msg_text(t), t))
    return store


def _to_rosbags(store, type_name, value):
    cls = store.types[type_name]
    kwargs = {}
    for f in schemas.get_spec(type_name).fields:
        v = value[f.name]
        if f.is_nested and f.array:
            v = [_to_rosbags(store, f.base_type, x) for x in v]
        elif f.is_nested:
            v = _to_rosbags(store, f.base_type, v)
        elif f.array and f.base_type != 'string':
            v = np.asarray(v, dtype={'float64': np.float64, 'uint32': np.uint32}[f.base_type])
        kwargs[f.name] = v
    return cls(**kwargs)


@pytest.mark.parametrize('type_name', ELIRL_TYPES)
def test_bytes_match_rosbags(type_name):
    store = _rosbags_store()
    msg = sample_messages(np.random.default_rng(1))[type_name]
    theirs = store.serialize_cdr(_to_rosbags(store, type_name, msg), type_name)
    ours = cdr.serialize(msg, type_name)
    assert ours == bytes(theirs)
    decoded = store.deserialize_cdr(ours, type_name)
    assert bytes(store.serialize_cdr(decoded, type_name)) == ours


@pytest.mark.parametrize('type_name', ELIRL_TYPES)
def test_bytes_match_rclpy(type_name):
    serialization = pytest.importorskip('rclpy.serialization')
    elirl_msg = pytest.importorskip('elirl_msgs.msg')
    msg = sample_messages(np.random.default_rng(2))[type_name]

    def build(tname, value):
        pkg, _, name = tname.split('/')
        module = {'elirl_msgs': elirl_msg}.get(pkg)
        if module is None:
            module = __import__(f'{pkg}.msg', fromlist=[name])
        obj = getattr(module, name)()
        for f in schemas.get_spec(tname).fields:
            v = value[f.name]
            if f.is_nested and f.array:
                v = [build(f.base_type, x) for x in v]
            elif f.is_nested:
                v = build(f.base_type, v)
            elif f.array and f.base_type != 'string':
                v = [float(x) if f.base_type == 'float64' else int(x) for x in v]
            setattr(obj, f.name, v)
        return obj

    ros_msg = build(type_name, msg)
    theirs = np.frombuffer(serialization.serialize_message(ros_msg), dtype=np.uint8)
    ours = np.frombuffer(cdr.serialize(msg, type_name), dtype=np.uint8)
    # rmw_serialize sizes its buffer by an estimate: junk may follow the message.
    assert theirs.size >= ours.size
    # Fast-CDR leaves alignment padding uninitialised (ours is zero): every byte
    # that is not zero in ours is the same in theirs ...
    nonzero = ours != 0
    assert np.array_equal(theirs[:ours.size][nonzero], ours[nonzero])
    # ... and rclpy's bytes decode to exactly our message, padding aside.
    _assert_same(cdr.deserialize(theirs.tobytes(), type_name), msg)
    assert cdr.serialize(cdr.deserialize(theirs.tobytes(), type_name), type_name) == \
        ours.tobytes()
    back = serialization.deserialize_message(cdr.serialize(msg, type_name), type(ros_msg))
    assert back == ros_msg


def test_empty_sequence_not_aligned():
    # uint8 after an empty float64[]: Fast-CDR aligns array data only when non-empty.
    spec_text = 'float64[] a\nuint8 b\n'
    assert schemas.register_msg('t_msgs/A', spec_text) == 't_msgs/msg/A'
    data = cdr.serialize({'a': [], 'b': 7}, 't_msgs/msg/A')
    assert data == cdr.CDR_LE_HEADER + b'\x00\x00\x00\x00\x07'
    assert cdr.deserialize(data, 't_msgs/msg/A').b == 7
    data = cdr.serialize({'a': [1.0], 'b': 7}, 't_msgs/msg/A')
    assert len(data) == 4 + 4 + 4 + 8 + 1  # count, pad to 8, double, byte


def test_empty_message_has_one_byte():
    # rosidl gives an empty message a uint8 member; callers need not pass it.
    assert schemas.register_msg('t_msgs/msg/Empty', '# nothing\n') == 't_msgs/msg/Empty'
    data = cdr.serialize({}, 't_msgs/msg/Empty')
    assert data == cdr.CDR_LE_HEADER + b'\x00'
    assert cdr.serialize(cdr.deserialize(data, 't_msgs/msg/Empty', strict=True),
                         't_msgs/msg/Empty') == data


def test_decode_errors():
    t = 'elirl_msgs/msg/GroupProjection'
    data = cdr.serialize({'group_id': 'g', 'rows': 1, 'cols': 1, 'data': [2.0]}, t)
    with pytest.raises(CdrError, match='shorter than the 4-byte CDR header'):
        cdr.deserialize(b'\x00\x01', t)
    with pytest.raises(CdrError, match='unsupported encapsulation'):
        cdr.deserialize(b'\x00\x07' + data[2:], t)
    with pytest.raises(CdrError, match='truncated or not this type'):
        cdr.deserialize(data[:-3], t)
    with pytest.raises(CdrError, match='bytes left after the message'):
        cdr.deserialize(data + b'\x00' * 8, t, strict=True)
    assert cdr.deserialize(data + b'junk' * 4, t).data[0] == 2.0  # rclpy-style tail
    bad = bytearray(data)
    bad[4:8] = (5).to_bytes(4, 'little')  # string length past its NUL
    with pytest.raises(CdrError):
        cdr.deserialize(bytes(bad), t)


def test_big_endian_decode():
    t = 'elirl_msgs/msg/GroupProjection'
    be = (b'\x00\x00\x00\x00' + (2).to_bytes(4, 'big') + b'g\x00' + b'\x00\x00'
          + (1).to_bytes(4, 'big') + (1).to_bytes(4, 'big') + (1).to_bytes(4, 'big')
          + b'\x00' * 4 + np.array([2.5], dtype='>f8').tobytes())
    m = cdr.deserialize(be, t)
    assert (m.group_id, m.rows, m.cols, list(m.data)) == ('g', 1, 1, [2.5])


def test_encode_errors():
    t = 'elirl_msgs/msg/GroupProjection'
    good = {'group_id': 'g', 'rows': 1, 'cols': 1, 'data': [2.0]}
    with pytest.raises(CdrError, match="no field 'rows'"):
        cdr.serialize({'group_id': 'g'}, t)
    with pytest.raises(CdrError, match=r'rows must be in \[0, 4294967295\] \(uint32\); got -1'):
        cdr.serialize({**good, 'rows': -1}, t)
    with pytest.raises(CdrError, match='rows must be an integer'):
        cdr.serialize({**good, 'rows': 1.5}, t)
    with pytest.raises(CdrError, match='group_id must be a str'):
        cdr.serialize({**good, 'group_id': 3}, t)
    with pytest.raises(CdrError, match='must not contain NUL'):
        cdr.serialize({**good, 'group_id': 'a\x00'}, t)
    d = 'elirl_msgs/msg/Demonstration'
    demo = sample_messages(np.random.default_rng(0))[d]
    with pytest.raises(CdrError, match=r'states must be in \[0, 4294967295\]'):
        cdr.serialize({**demo, 'states': [0, -2]}, d)
    with pytest.raises(CdrError, match='states must hold integers'):
        cdr.serialize({**demo, 'states': [0.5]}, d)
