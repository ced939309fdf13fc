"""
Entry point of ``python -m elirl_ros.bag info|learn|synth|generate``.

The commands are offline applications and live above the bag layer
(:mod:`elirl_ros.offline.cli`); this entry point holds BLAS to one thread
(:func:`elirl_ros.blas.hold_blas_threads`: live learning equals offline learning
bit for bit only with the same BLAS threading) and runs them. It is an entry
point in the layering rules (``test/test_layering.py``), so it may import upward.
The names below are re-exported for older callers.
"""

import sys

from elirl_ros.blas import hold_blas_threads

hold_blas_threads()

from elirl_ros.engine.params import config_from_params_file as _load_config  # noqa: E402,F401
from elirl_ros.offline.cli import main  # noqa: E402
from elirl_ros.offline.generate import write_synth_bag as write_task_bag  # noqa: E402,F401
from elirl_ros.offline.learn import learn_from_bag  # noqa: E402,F401

__all__ = ['main', 'learn_from_bag', 'write_task_bag']

if __name__ == '__main__':
    sys.exit(main())
