"""Evaluation metrics for learned rewards (spec 6.5, 6.6)."""

from elirl_ros.eval.metrics import (expected_value_difference, greedy_policy,
                                    normalised_reward_distance)

__all__ = [
    "expected_value_difference",
    "greedy_policy",
    "normalised_reward_distance",
]
