"""
The algorithm core of elirl_ros: numpy/scipy only, no ROS import.

The public names, importable from here (each is loaded on first use, so ``import
elirl_ros.core`` alone stays cheap and loads no scipy)::

    from elirl_ros.core import ELIRL, MaxEntIRL, TabularMDP, sample_demos, soft_policy

=====================  ==================================  =============================
name                   what                                module
=====================  ==================================  =============================
``ELIRL``              the lifelong learner (basis L,      :mod:`elirl_ros.core.elirl`
                       codes s; spec 1-2)
``CrossDomainELIRL``   ELIRL over feature spaces of        :mod:`elirl_ros.core.crossdomain`
                       different dimensions (spec 5)
``MaxEntIRL``          the discrete base learner (spec 3)  :mod:`elirl_ros.core.maxent`
``AMEIRL``             the continuous base learner         :mod:`elirl_ros.core.ameirl`
                       (spec 4)
``TabularMDP``         a discrete MDP, sparse transitions  :mod:`elirl_ros.core.mdp`
``sample_demos``       demonstrations from a policy        :mod:`elirl_ros.core.mdp`
``soft_policy``        the MaxEnt (soft-optimal) policy    :mod:`elirl_ros.core.maxent`
``make_task``          a continuous task (dynamics +       :mod:`elirl_ros.core.continuous`
                       features)
``TaskFit``            a base learner's (alpha, hessian)   :mod:`elirl_ros.core.base`
``BaseLearner``        the base-learner interface          :mod:`elirl_ros.core.base`
``ElirlError``,        the bases of every error / warning  :mod:`elirl_ros.core.errors`
``ElirlWarning``       the package raises / issues
``FitError``,          a fit that fails / does not         :mod:`elirl_ros.core.base`
``ConvergenceWarning`` converge
=====================  ==================================  =============================
"""

import importlib
from typing import Any, List

_WHERE = {
    'ELIRL': 'elirl', 'CrossDomainELIRL': 'crossdomain', 'MaxEntIRL': 'maxent',
    'AMEIRL': 'ameirl', 'TabularMDP': 'mdp', 'sample_demos': 'mdp', 'soft_policy': 'maxent',
    'make_task': 'continuous', 'TaskFit': 'base', 'BaseLearner': 'base',
    'ElirlError': 'errors', 'ElirlWarning': 'errors', 'FitError': 'base',
    'ConvergenceWarning': 'base',
}

__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    """Load a public name's module on first use (PEP 562)."""
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
    value = getattr(importlib.import_module(f'{__name__}.{module}'), name)
    globals()[name] = value
    return value


def __dir__() -> List[str]:
    return sorted(set(globals()) | set(__all__))
