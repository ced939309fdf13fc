"""
Baseline IRL methods the experiments compare ELIRL against (ROS-free).

* :class:`~elirl_ros.baselines.mtmlirl.MTMLIRL`: multi-task maximum-likelihood
  IRL (Babes et al. 2011), the batch peer of Appendix B / spec 6.3.
"""

from elirl_ros.baselines.mtmlirl import MTMLIRL, weighted_log_likelihood

__all__ = ["MTMLIRL", "weighted_log_likelihood"]
