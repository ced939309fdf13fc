"""Tests for elirl_ros.convert (message <-> engine records, attribute access only)."""

from types import SimpleNamespace

import numpy as np
import pytest

from elirl_ros import convert
from elirl_ros.bag import cdr
from elirl_ros.engine import DemoRecord, KnowledgeBaseState, TaskReward, TaskSpec

from test_engine import make_demo, make_spec


def test_stamp_round_trip():
    for ns in (0, 1, 999_999_999, 1_000_000_000, 1_700_000_000_123_456_789, -1):
        st = convert.ns_to_stamp(ns)
        assert 0 <= st['nanosec'] < 1_000_000_000
        assert convert.stamp_to_ns(SimpleNamespace(**st)) == ns


def test_task_spec_through_cdr():
    spec = make_spec('task-1', 3, group_id='g')
    t = 'elirl_msgs/msg/TaskDescription'
    msg = cdr.deserialize(cdr.serialize(convert.task_spec_to_dict(spec, stamp_ns=5), t), t)
    assert convert.task_spec_from_msg(msg) == spec
    fields = convert.task_spec_to_dict(spec)
    del fields['header']
    other = TaskSpec(**{**fields, 'discount': 0.5})
    assert other.differences(spec) == ['discount']


def test_demo_through_cdr():
    demo = make_demo('task-1', 4)
    data = cdr.serialize(convert.demo_to_dict(demo), 'elirl_msgs/msg/Demonstration')
    back = convert.demo_from_msg(cdr.deserialize(data, 'elirl_msgs/msg/Demonstration'))
    assert back.task_id == demo.task_id and back.stamp_ns == demo.stamp_ns
    assert np.array_equal(back.states, demo.states)
    assert np.array_equal(back.actions, demo.actions)
    assert isinstance(back, DemoRecord)


def test_task_spec_from_mdp():
    from elirl_ros.core.mdp import TabularMDP
    from elirl_ros.engine import DiscreteKind
    spec = make_spec('m', 8)
    mdp = DiscreteKind().build_model(spec)
    again = convert.task_spec_from_mdp('m', mdp)
    mdp2 = DiscreteKind().build_model(again)
    assert isinstance(mdp2, TabularMDP)
    assert (mdp.P != mdp2.P).nnz == 0
    assert np.array_equal(mdp.features, mdp2.features)
    assert again.discount == spec.discount and again.horizon == 0


def _reward():
    return TaskReward('t', 'g', np.array([1.0, 2.0]), np.array([0.5]), np.array([3.0, 4.0]),
                      7, 11, True, 1.25, np.zeros(3))


def test_fill_task_reward_namespace():
    msg = SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=0, nanosec=0)))
    convert.fill_task_reward(msg, _reward(), stamp_ns=2_000_000_003)
    assert (msg.task_id, msg.group_id, msg.theta, msg.code, msg.alpha) == \
        ('t', 'g', [1.0, 2.0], [0.5], [3.0, 4.0])
    assert (msg.num_demonstrations, msg.version, msg.converged, msg.nll) == (7, 11, True, 1.25)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (2, 3)
    with pytest.raises(TypeError, match='reward must be a TaskReward or TaskUpdate'):
        convert.fill_task_reward(msg, {'theta': []})


def test_fill_knowledge_base_namespace():
    kb = KnowledgeBaseState(np.arange(6.0).reshape(3, 2), ('a', 'b'),
                            np.array([[1.0, 0.0], [0.0, 1.0]]), 2, 5)
    msg = convert.fill_knowledge_base(SimpleNamespace(header=None), kb)
    assert (msg.rows, msg.cols, msg.basis) == (3, 2, [0.0, 1.0, 2.0, 3.0, 4.0, 5.0])
    assert msg.task_ids == ['a', 'b'] and msg.codes == [1.0, 0.0, 0.0, 1.0]
    assert (msg.num_tasks_trained, msg.version) == (2, 5)


def test_fill_real_messages():
    msgs = pytest.importorskip('elirl_msgs.msg')
    serialization = pytest.importorskip('rclpy.serialization')
    m = convert.fill_task_reward(msgs.TaskReward(), _reward(), stamp_ns=10)
    back = cdr.deserialize(serialization.serialize_message(m), 'elirl_msgs/msg/TaskReward')
    assert list(back.theta) == [1.0, 2.0] and back.num_demonstrations == 7
    kb = KnowledgeBaseState(np.ones((2, 1)), ('a',), np.ones((1, 1)), 1, 3)
    k = convert.fill_knowledge_base(msgs.KnowledgeBase(), kb)
    back = cdr.deserialize(serialization.serialize_message(k), 'elirl_msgs/msg/KnowledgeBase')
    assert list(back.task_ids) == ['a'] and back.version == 3
    # And rclpy messages convert to engine records like the decoded bag messages do.
    spec = make_spec('r', 1)
    d = msgs.TaskDescription()
    for key, value in convert.task_spec_to_dict(spec).items():
        if key != 'header':
            setattr(d, key, value.tolist() if isinstance(value, np.ndarray) else value)
    assert convert.task_spec_from_msg(d) == spec
