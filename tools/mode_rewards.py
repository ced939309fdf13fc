"""
Record every learning mode's rewards on the sample bags (issue 27: behaviour unchanged).

Replays ``bags/*.mcap`` through :func:`elirl_ros.offline.learn.learn_from_bag` once
per mode of :data:`MODES` (the encodings, the row-sparse L step, the shared-support
read-out, cross-domain, the Hessians) and keeps, per task, theta, the code s and
alpha after the replay and after ``reoptimize()``, plus L. ``test/data/mode_rewards.npz``
was written by this tool from the code before the lifelong-learner seam (issue 27);
``test/test_lifelong_seam.py`` compares today's code with it within the portability
rule's ``LEARNED`` tolerance (``test/committed.py``).

Usage: ``python tools/mode_rewards.py OUT.npz``.
"""

from __future__ import annotations

import os
import sys
import warnings
from typing import Dict, Tuple

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: mode name -> (bag under bags/, EngineConfig overrides).
MODES: Dict[str, Tuple[str, Dict[str, object]]] = {
    'objectworld-paper': ('objectworld_sample.mcap', {}),
    'objectworld-exact': ('objectworld_sample.mcap', {'hessian': 'exact'}),
    'objectworld-direct': ('objectworld_sample.mcap', {'encoding': 'direct'}),
    'objectworld-map': ('objectworld_sample.mcap', {'encoding': 'map', 'prior_weight': 0.5}),
    'objectworld-rho': ('objectworld_sample.mcap', {'rho': 0.05}),
    'objectworld-support': ('objectworld_sample.mcap', {'rho': 0.05, 'support_size': 4}),
    'objectworld-crossdomain': ('objectworld_sample.mcap',
                                {'cross_domain': True, 'latent_dim': 4, 'psi_prior': 'initial'}),
    'highway-paper': ('highway_sample.mcap', {'k': 2}),
    'navigation-paper': ('navigation_sample.mcap', {'k': 3}),
    'navigation-crossdomain': ('navigation_sample.mcap', {'k': 3, 'cross_domain': True}),
}


def mode_rewards(mode: str) -> Dict[str, np.ndarray]:
    """Return ``{'<mode>/<stage>/<task>/<theta|s|alpha>': array, '<mode>/<stage>/L': L}``."""
    from elirl_ros.engine import EngineConfig
    from elirl_ros.offline.learn import learn_from_bag

    bag, overrides = MODES[mode]
    config = EngineConfig(**overrides)  # type: ignore[arg-type]
    out: Dict[str, np.ndarray] = {}
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        engine, _ = learn_from_bag(os.path.join(ROOT, 'bags', bag), config)
        try:
            for stage in ('learned', 'reoptimized'):
                if stage == 'reoptimized':
                    engine.reoptimize()
                for rw in engine.rewards():
                    for name in ('theta', 's', 'alpha'):
                        out[f'{mode}/{stage}/{rw.task_id}/{name}'] = np.array(getattr(rw, name))
                out[f'{mode}/{stage}/L'] = np.array(engine.knowledge_base().L)
        finally:
            engine.close()
    return out


def all_mode_rewards() -> Dict[str, np.ndarray]:
    """Return :func:`mode_rewards` of every mode in :data:`MODES`, merged."""
    out: Dict[str, np.ndarray] = {}
    for mode in MODES:
        out.update(mode_rewards(mode))
    return out


def main(argv: list) -> int:
    """Write every mode's rewards to ``argv[0]`` (an ``.npz``)."""
    if len(argv) != 1:
        print(__doc__.strip().splitlines()[-1], file=sys.stderr)
        return 2
    np.savez_compressed(argv[0], **all_mode_rewards())
    print(f'wrote {argv[0]} ({len(MODES)} modes)')
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
