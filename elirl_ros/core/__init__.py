"""
The algorithm core of elirl_ros: numpy/scipy only, no ROS import.

The public names, importable from here (each is loaded on first use, so ``import
elirl_ros.core`` alone stays cheap and loads no scipy)::

    from elirl_ros.core import ELIRL, MaxEntIRL, TabularMDP, sample_demos, soft_policy

=======================  ==================================  =============================
name                     what                                module
=======================  ==================================  =============================
``ELIRL``                the lifelong learner (basis L,      :mod:`elirl_ros.core.elirl`
                         codes s; spec 1-2)
``CrossDomainELIRL``     ELIRL over feature spaces of        :mod:`elirl_ros.core.crossdomain`
                         different dimensions (spec 5)
``MaxEntIRL``            the discrete base learner (spec 3)  :mod:`elirl_ros.core.maxent`
``AMEIRL``               the continuous base learner         :mod:`elirl_ros.core.ameirl`
                         (spec 4)
``TabularMDP``           a discrete MDP, sparse transitions  :mod:`elirl_ros.core.mdp`
``sample_demos``         demonstrations from a policy        :mod:`elirl_ros.core.mdp`
``soft_policy``          the MaxEnt (soft-optimal) policy    :mod:`elirl_ros.core.maxent`
``make_task``            a continuous task (dynamics +       :mod:`elirl_ros.core.continuous`
                         features)
``TaskFit``              a base learner's (alpha, hessian)   :mod:`elirl_ros.core.base`
``BaseLearner``          the base-learner interface          :mod:`elirl_ros.core.base`
``ElirlError``,          the bases of every error / warning  :mod:`elirl_ros.core.errors`
``ElirlWarning``         the package raises / issues
``FitError``,            a fit that fails / does not         :mod:`elirl_ros.core.base`
``ConvergenceWarning``   converge
=======================  ==================================  =============================
"""

from typing import TYPE_CHECKING

from elirl_ros.core._lazy import lazy_attributes

if TYPE_CHECKING:  # pragma: no cover - the lazy names below, for type checkers
    from elirl_ros.core.ameirl import AMEIRL
    from elirl_ros.core.base import BaseLearner, ConvergenceWarning, FitError, TaskFit
    from elirl_ros.core.continuous import make_task
    from elirl_ros.core.crossdomain import CrossDomainELIRL
    from elirl_ros.core.elirl import ELIRL
    from elirl_ros.core.errors import ElirlError, ElirlWarning
    from elirl_ros.core.maxent import MaxEntIRL, soft_policy
    from elirl_ros.core.mdp import TabularMDP, sample_demos

_WHERE = {
    'ELIRL': 'elirl', 'CrossDomainELIRL': 'crossdomain', 'MaxEntIRL': 'maxent',
    'AMEIRL': 'ameirl', 'TabularMDP': 'mdp', 'sample_demos': 'mdp', 'soft_policy': 'maxent',
    'make_task': 'continuous', 'TaskFit': 'base', 'BaseLearner': 'base',
    'ElirlError': 'errors', 'ElirlWarning': 'errors', 'FitError': 'base',
    'ConvergenceWarning': 'base',
}

__all__ = [
    'AMEIRL', 'BaseLearner', 'ConvergenceWarning', 'CrossDomainELIRL', 'ELIRL', 'ElirlError',
    'ElirlWarning', 'FitError', 'MaxEntIRL', 'TabularMDP', 'TaskFit', 'make_task',
    'sample_demos', 'soft_policy',
]
__getattr__, __dir__ = lazy_attributes(__name__, _WHERE)
