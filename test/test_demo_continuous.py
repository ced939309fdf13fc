"""ROS-free parts of the continuous step of ``make demo`` (elirl_ros.demo.continuous_demo)."""

import os

import numpy as np

import committed

from elirl_ros import demo
from elirl_ros.core.continuous import validate_continuous_demos

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BAG = os.path.join(ROOT, 'bags', 'navigation_sample.mcap')


def test_read_continuous_tasks_matches_the_generator():
    from elirl_ros.offline.generate import make_tasks, read_true_rewards
    tasks, demos = demo.read_continuous_tasks(BAG)
    true = read_true_rewards(BAG)
    gen = make_tasks('navigation', 8, 3, None, 20, 0)
    assert list(tasks) == list(true) == [t.task_id for t in gen]
    for t, g in zip(tasks, gen):
        assert tasks[t].n_features == 10 and np.array_equal(true[t], g.theta_true)
        assert len(demos[t]) == 3
        validate_continuous_demos(tasks[t], demos[t])
        for (xs, us), (gx, gu) in zip(demos[t], g.demos):   # committed bag: tolerance
            committed.assert_close(xs, gx, **committed.OPTIMISED, what=f'{t} states')
            committed.assert_close(us, gu, **committed.OPTIMISED, what=f'{t} actions')
