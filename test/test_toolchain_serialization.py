"""elirl_msgs built from msg_schemas/ serialises and deserialises losslessly (CDR)."""

import math

import pytest

from ros_helpers import message_to_dict, require_ros, sample_demonstration

rclpy = require_ros()

from elirl_msgs import msg as elirl_msg  # noqa: E402
from elirl_msgs import srv as elirl_srv  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402


def _roundtrip(msg):
    data = serialize_message(msg)
    assert isinstance(data, bytes) and len(data) > 0
    return deserialize_message(data, type(msg))


def _task_description():
    m = elirl_msg.TaskDescription()
    m.header.stamp.sec = 12
    m.header.frame_id = 'world'
    m.task_id = 'gridworld-3'
    m.group_id = 'grid'
    m.kind = elirl_msg.TaskDescription.KIND_DISCRETE
    m.num_states, m.num_actions, m.feature_dim = 3, 2, 4
    m.features = [0.1 * k for k in range(12)]
    m.transition_rows = [0, 1, 2, 3, 4, 5, 5]
    m.transition_cols = [1, 2, 0, 1, 2, 0, 1]
    m.transition_probs = [1.0, 1.0, 1.0, 1.0, 1.0, 0.25, 0.75]
    m.discount = 0.9
    m.horizon = 0
    m.dynamics = 'point_mass'
    m.dynamics_params = [0.05, 1.5]
    m.feature_family = 'gaussian_bumps'
    m.feature_params = [math.pi, -math.e, 1e-300, 1e300]
    return m


def _knowledge_base():
    m = elirl_msg.KnowledgeBase()
    m.rows, m.cols = 3, 2
    m.basis = [1.0, -2.0, 3.5, 0.0, 1e-12, -7.25]
    m.task_ids = ['a', 'b', 'ünïcödé']
    m.codes = [0.0, 1.0, 2.0, 0.0, 0.5, -0.5]
    m.num_tasks_trained = 3
    m.version = 2 ** 63 + 5
    p = elirl_msg.GroupProjection(group_id='g1', rows=2, cols=3, data=[1, 0, 0, 0, 1, 0])
    m.projections = [p, elirl_msg.GroupProjection(group_id='g2')]
    return m


def _task_reward():
    return elirl_msg.TaskReward(task_id='t', group_id='', theta=[0.5, -0.5, 2.0],
                                code=[0.0, 1.25], alpha=[0.4, -0.6, 2.1],
                                num_demonstrations=7, version=9, converged=True,
                                nll=12.5)


@pytest.mark.parametrize('make', [
    lambda: sample_demonstration(0),
    lambda: sample_demonstration(5, length=50),
    lambda: elirl_msg.Demonstration(),
    _task_description,
    _knowledge_base,
    _task_reward,
], ids=['demo-discrete', 'demo-continuous-long', 'demo-empty', 'task-description',
        'knowledge-base', 'task-reward'])
def test_message_roundtrip_preserves_every_field(make):
    msg = make()
    back = _roundtrip(msg)
    assert message_to_dict(back) == message_to_dict(msg)
    assert back == msg


def test_roundtrip_detects_a_changed_field():
    # the comparison above can fail: a changed array element makes the dicts differ
    a = sample_demonstration(1)
    b = _roundtrip(a)
    b.state_sequence[3] += 1e-9
    assert message_to_dict(a) != message_to_dict(b)


def test_service_types_roundtrip():
    req = elirl_srv.GetTaskReward.Request(task_id='task-1')
    assert _roundtrip(req) == req
    resp = elirl_srv.GetTaskReward.Response(found=True, message='', reward=_task_reward(),
                                            state_rewards=[1.0, 2.0, -3.0])
    assert message_to_dict(_roundtrip(resp)) == message_to_dict(resp)
    lt = elirl_srv.ListTasks.Response(task_ids=['a', 'b'], group_ids=['', 'g'],
                                      num_demonstrations=[1, 2], has_reward=[True, False],
                                      version=4)
    assert message_to_dict(_roundtrip(lt)) == message_to_dict(lt)


def test_constants_are_generated():
    assert elirl_msg.Demonstration.KIND_DISCRETE == 0
    assert elirl_msg.Demonstration.KIND_CONTINUOUS == 1
    assert elirl_msg.TaskDescription.KIND_CONTINUOUS == 1


def test_uint32_array_rejects_negative_values():
    with pytest.raises((AssertionError, OverflowError)):
        elirl_msg.Demonstration(states=[-1])
