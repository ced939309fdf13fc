"""
Entry point kept for ``python -m elirl_ros.bag.generate`` and older imports.

The generator is an offline application and lives above the bag layer, in
:mod:`elirl_ros.offline.generate`; this module re-exports its names. It is an
entry point in the layering rules (``test/test_layering.py``): the only module
in ``bag/`` besides ``__main__`` that may import from a higher layer.
"""

import sys

from elirl_ros.offline.generate import (  # noqa: F401
    DEMO_QOS, DEMO_TYPE, DOMAINS, REWARD_TYPE, TASK_QOS, TASK_TYPE, TRUTH_QOS, __all__,
    add_arguments, build_parser, chain_tasks, main, make_tasks, message_order,
    read_true_rewards, run, topic_names, write_synth_bag, write_tasks_bag,
)

if __name__ == '__main__':
    sys.exit(main())
