"""
The paper's experiments (spec 6.6) as reproducible, reported runs (ROS-free).

``python -m elirl_ros.experiments <name> [--quick]`` with ``name`` in
``objectworld``, ``highway``, ``objectworld_small`` (the protocol of
:mod:`~elirl_ros.experiments.protocol`, reported by
:mod:`~elirl_ros.experiments.report`) or ``regimes`` (the study of when transfer
helps, :mod:`~elirl_ros.experiments.regimes`). Results go to ``results/<name>/``
(``results/<name>_quick/`` for quick runs).
"""

from elirl_ros.experiments.configs import EXPERIMENTS, get_config
from elirl_ros.experiments.protocol import ExperimentConfig, Variant, run_experiment

__all__ = ["EXPERIMENTS", "ExperimentConfig", "Variant", "get_config", "run_experiment"]
