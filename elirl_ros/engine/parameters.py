"""
The one table of parameters: the learner and fitter nodes', and :class:`EngineConfig`'s.

Every parameter is one :class:`Parameter` row of :data:`PARAMETERS` (in the order
the nodes declare them and ``EngineConfig`` lists its fields): its type, default,
inclusive range (and whether the lower bound is strict, ``lam > 0``), allowed
strings, help text, whether it is read-only at runtime, which nodes declare it,
whether it is an ``EngineConfig`` field and which lifelong-learner constructor
keyword it feeds. The combinations that are refused are the :data:`RULES`.

Made from the table:

* the nodes' ``ParameterDescriptor`` s (:mod:`elirl_ros.node.params`) and their
  check of a value, :func:`check` (type, finiteness, range, choices: the messages
  the learner logs and ``ros2 param set`` prints);
* :class:`~elirl_ros.engine.records.EngineConfig`'s defaults and its validation,
  :func:`check_config` (the field's kind and bounds, then :func:`check_rules`);
* the keywords of the lifelong learner's constructor, :func:`learner_kwargs`;
* what a knowledge base is tied to, :func:`learning_params`;
* the documentation's parameter table, :func:`markdown_table` (``python
  tools/parameter_table.py`` writes it into ``docs/parameters.md``;
  ``test/test_parameters.py`` checks the page holds it).

A new ELIRL knob ``ELIRL(gamma=...)`` is therefore one row here (with
``learner_args={ELIRL: 'gamma'}``, and ``omit_at`` its paper value so that
knowledge bases saved before it resume), the ``EngineConfig`` field ``gamma``
(typed, ``= engine_default('gamma')``) and the one class that uses it; then
``python tools/parameter_table.py`` for the docs.

numpy and the standard library only (no ROS, no learning code).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
import types
from typing import TYPE_CHECKING, Any, Callable, Dict, Mapping, Optional, Tuple, Type

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from elirl_ros.engine.records import EngineConfig

__all__ = [
    'Parameter', 'Requires', 'PARAMETERS', 'RULES', 'LEARNER_NODE', 'FITTER_NODE', 'ELIRL',
    'CROSS_DOMAIN', 'LEARNERS', 'HESSIAN_METHODS', 'ENCODING_MODES', 'SUPPORT_RANKS',
    'PSI_PRIORS', 'SOLVERS',
    'DEMONSTRATION_DURABILITIES', 'check', 'check_config', 'check_rules', 'config_error',
    'constraint_text', 'engine_default', 'engine_names', 'engine_values', 'learner_kwargs',
    'learning_params', 'markdown_table', 'node_parameters', 'vocabulary_names',
]

#: The nodes that declare parameters (:attr:`Parameter.nodes`).
LEARNER_NODE = 'learner'
FITTER_NODE = 'fitter'

#: The lifelong learners whose constructor keywords the table feeds
#: (:attr:`Parameter.learner_args`): :class:`elirl_ros.core.elirl.ELIRL` and
#: :class:`elirl_ros.core.crossdomain.CrossDomainELIRL`.
ELIRL = 'elirl'
CROSS_DOMAIN = 'crossdomain'
LEARNERS = (ELIRL, CROSS_DOMAIN)

#: The base-learner Hessians of spec 3.3 (``MaxEntIRL(hessian=...)``).
HESSIAN_METHODS = ('exact', 'covariance', 'sampled', 'identity')
#: ELIRL's encoding modes (``elirl_ros.core.variants.ENCODINGS``; repeated here so that
#: the engine's records import numpy only): the paper's, direct encoding, MAP.
ENCODING_MODES = ('paper', 'direct', 'map')
#: how a shared support ranks the features (elirl_ros.core.lifelong.readout.SUPPORT_RANKS)
SUPPORT_RANKS = ('basis', 'evidence')
#: ELIRL's L-step solvers (``elirl_ros.core.lifelong.solvers.SOLVERS``).
SOLVERS = ('exact', 'iterative')
#: Centres of the cross-domain ridge on each Psi_g.
PSI_PRIORS = ('zero', 'initial', 'correspondence')
#: Durabilities of the learner's ``demonstrations`` subscription.
DEMONSTRATION_DURABILITIES = ('volatile', 'transient_local')

_BOTH = (LEARNER_NODE, FITTER_NODE)


@dataclasses.dataclass(frozen=True)
class Parameter:
    """
    One parameter: what the nodes declare, what ``EngineConfig`` holds, what the docs say.

    Attributes
    ----------
    name : str
    type : {bool, int, float, str}
        The ROS type (``default`` has it).
    default
        The nodes' default (for :attr:`optional` ones the "none" value, 0 or '').
    help : str
        The ``ros2 param describe`` description.
    readme : str
        The docs table's "meaning" (``help`` when empty).
    lo, hi : float or int, optional
        Inclusive range (declared as a ROS range); both or neither.
    strict : bool
        The lower bound is strict (``lam > 0``): ``lo`` itself is refused.
    choices : tuple of str
        The allowed strings (empty: any string).
    optional : bool
        0 / '' stand for None in ``EngineConfig`` (``vi_tol``, ``n_sampled``,
        ``knowledge_base``): its default is then None and a value given must not
        be the "none" one (so ``vi_tol > 0``, ``n_sampled >= 1``).
    read_only : bool
        Fixed after start-up (learning parameters: a knowledge base is tied to them).
    nodes : tuple of str
        Which nodes declare it: :data:`LEARNER_NODE` and/or :data:`FITTER_NODE`.
    engine : bool
        An :class:`~elirl_ros.engine.records.EngineConfig` field (same name).
    learner_args : mapping
        Lifelong learner (:data:`ELIRL`, :data:`CROSS_DOMAIN`) -> the keyword of its
        constructor this parameter feeds, e.g. ``lam``: ``{'elirl': 'lam',
        'crossdomain': 'basis_ridge'}`` (see :func:`learner_kwargs`).
    constraints : str
        ``additional_constraints`` of the descriptor (derived when empty, see
        :func:`constraint_text`).
    readme_range : str
        The docs table's "range" (derived when empty).
    learned : bool
        An ``EngineConfig`` field that determines what is learned: part of
        :func:`learning_params`, which a knowledge base is tied to (False for
        ``knowledge_base``, ``max_buffered_demos``).
    omit_at : tuple
        Values at which :func:`learning_params` leaves the field out, so that
        knowledge bases saved before it existed still resume (``rho`` 0).
    only_when : (str, value), optional
        :func:`learning_params` holds the field only when that other field has
        that value (``prior_weight`` only with ``encoding`` ``'map'``).

    """

    name: str
    type: Type[Any]
    default: Any
    help: str
    readme: str = ''
    lo: Optional[float] = None
    hi: Optional[float] = None
    strict: bool = False
    choices: Tuple[str, ...] = ()
    optional: bool = False
    read_only: bool = True
    nodes: Tuple[str, ...] = (LEARNER_NODE,)
    engine: bool = False
    learner_args: Mapping[str, str] = dataclasses.field(default_factory=dict, hash=False)
    constraints: str = ''
    readme_range: str = ''
    learned: bool = True
    omit_at: Tuple[Any, ...] = ()
    only_when: Optional[Tuple[str, Any]] = None

    def __post_init__(self) -> None:
        if type(self.default) is not self.type:
            raise TypeError(f'{self.name}: default {self.default!r} is not a '
                            f'{self.type.__name__}')
        if (self.lo is None) != (self.hi is None) or (self.strict and self.lo is None):
            raise TypeError(f'{self.name}: give both bounds or none (strict needs lo)')
        unknown = set(self.learner_args) - set(LEARNERS)
        if unknown:
            raise TypeError(f'{self.name}: unknown learners {sorted(unknown)}')
        object.__setattr__(self, 'learner_args', types.MappingProxyType(dict(self.learner_args)))

    @property
    def engine_default(self) -> Any:
        """``EngineConfig``'s default: None for an optional parameter, else :attr:`default`."""
        return None if self.optional else self.default


@dataclasses.dataclass(frozen=True)
class Requires:
    """
    A combination rule: ``name`` off its ``neutral`` value needs ``other == value``.

    ``message`` is formatted with ``value`` (the value of ``name``).
    """

    name: str
    neutral: Any
    other: str
    value: Any
    message: str

    def error(self, values: Mapping[str, Any]) -> Optional[str]:
        """Return the message if ``values`` break the rule, else None."""
        v = values[self.name]
        if v != self.neutral and values[self.other] != self.value:
            return self.message.format(value=v)
        return None


def _both(keyword: str) -> Dict[str, str]:
    return {ELIRL: keyword, CROSS_DOMAIN: keyword}


_WHICH_MODE = '[Which encoding mode to use](#which-encoding-mode-to-use)'
#: ``only_when`` of the cross-domain learner's fields and of ``encoding='map'``'s
_CROSS = ('cross_domain', True)
_MAP = ('encoding', 'map')
_NAMED = ('psi_prior', 'correspondence')

_ROWS = (
    Parameter('k', int, 5, 'ELIRL latent dimension: columns of the shared basis L (spec 1)',
              'latent dimension: columns of the shared basis `L` (the paper\'s Eq. 4)', 1, 10000,
              engine=True, learner_args=_both('k')),
    Parameter('mu', float, 1.0, 'lasso weight on each task code s_t (spec 1)',
              'lasso weight on each task code `s_t` (the paper\'s Eq. 4)', 0.0, 1e9,
              engine=True, learner_args=_both('mu')),
    Parameter('lam', float, 1e-2, 'ridge weight on L (spec 1); > 0',
              'ridge weight on `L` (the paper\'s Eq. 4)', 0.0, 1e9, strict=True,
              engine=True, learner_args={ELIRL: 'lam', CROSS_DOMAIN: 'basis_ridge'}),
    Parameter('seed', int, 0, 'seed of ELIRL generator (L initialisation, column re-draws)',
              "ELIRL's generator (`L` initialisation, column re-draws)", 0, 2**31 - 1,
              nodes=_BOTH, engine=True, learner_args=_both('seed'),
              readme_range='0 .. 2^31−1'),
    Parameter('init_with_first_k', bool, True,
              'one-hot codes for the first k tasks (spec 2, orig)',
              'one-hot codes for the first `k` tasks (as the authors\' code initialises)',
              engine=True, learner_args=_both('init_with_first_k')),
    Parameter('hessian', str, 'covariance', 'base-learner Hessian (spec 3.3): exact, '
              'covariance, sampled or identity',
              'base-learner Hessian ([The algorithm](algorithm.md#33-the-hessian))',
              choices=HESSIAN_METHODS, nodes=_BOTH, engine=True),
    Parameter('l2', float, 1e-2, 'MaxEnt IRL L2 prior weight',
              'MaxEnt IRL L2 prior weight on alpha', 0.0, 1e9, nodes=_BOTH, engine=True),
    Parameter('tol', float, 1e-9, 'MaxEnt IRL relative tolerance; > 0',
              'MaxEnt IRL relative tolerance (L-BFGS)', 0.0, 1.0, strict=True, nodes=_BOTH,
              engine=True),
    Parameter('max_iter', int, 500, 'MaxEnt IRL L-BFGS iteration cap',
              'MaxEnt IRL L-BFGS iteration cap', 1, 10**7, nodes=_BOTH, engine=True),
    Parameter('vi_tol', float, 0.0, 'soft value-iteration tolerance; 0 = the base learner '
              'default', 'soft value-iteration tolerance; 0 = default (1e-10)', 0.0, 1.0,
              optional=True, nodes=_BOTH, engine=True),
    Parameter('n_sampled', int, 0, "rollouts for hessian='sampled'; 0 = the base learner "
              'default', 'rollouts for `hessian: sampled`; 0 = default (10 n)', 0, 10**7,
              optional=True, nodes=_BOTH, engine=True),
    Parameter('warm_start', bool, True, "start each refit from the task's previous alpha",
              nodes=_BOTH, engine=True),
    Parameter('max_buffered_demos', int, 1000, 'demonstrations held for tasks not described '
              'yet (oldest dropped on overflow)',
              'demonstrations held for tasks not described yet (oldest dropped)', 0, 10**7,
              nodes=_BOTH, engine=True, learned=False),
    Parameter('knowledge_base', str, '', 'directory to persist to and resume from; empty = '
              'no persistence', 'persist to and resume from it; empty = no persistence',
              optional=True, engine=True, learned=False, readme_range='directory',
              constraints='a directory path (created if missing), or empty'),
    Parameter('cross_domain', bool, False, 'learn groups of different feature dimensions '
              "together (spec 5): theta = Psi_g L s in each task's own space, group from "
              'TaskDescription.group_id; off = one ELIRL basis',
              'learn groups (`TaskDescription.group_id`) of different feature dimensions '
              "together (the paper's Appendix C): `theta_t = Psi_g L s_t` in the task's own "
              'feature space; '
              'the first task of a group fixes its `d_g` (another dimension later: '
              '`group_dim_mismatch`); `KnowledgeBase.projections` carries every `Psi_g`. '
              'Off: one ELIRL basis, exactly as without these keys', engine=True,
              omit_at=(False,)),
    Parameter('latent_dim', int, 5, 'cross_domain only: rows d of the shared L',
              '`cross_domain` only: rows `d` of `L` (`k`, `mu`, `lam` keep their meaning: '
              'columns, lasso weight, ridge on `L`)', 1, 10000, engine=True,
              learner_args={CROSS_DOMAIN: 'latent_dim'}, only_when=_CROSS),
    Parameter('psi_ridge', float, 1e-2, 'cross_domain only: ridge weight on each Psi_g '
              '(mu_2); > 0', '`cross_domain` only: ridge weight on each `Psi_g`', 0.0, 1e9,
              strict=True, engine=True, learner_args={CROSS_DOMAIN: 'psi_ridge'},
              only_when=_CROSS),
    Parameter('psi_prior', str, 'zero', "cross_domain only: centre of the Psi_g ridge, "
              "'zero' (spec C.1), 'initial' (the group's random first Psi_g) or "
              "'correspondence' (a named group: the map its TaskDescription.feature_names "
              'induce into feature_vocabulary; unnamed groups as initial)',
              "`cross_domain` only: centre of that ridge; `zero` is Appendix C's C.1, "
              "`initial` the group's random first `Psi_g`, `correspondence` (a group whose "
              'tasks send `TaskDescription.feature_names`) the map those names induce into '
              '`feature_vocabulary` (unnamed groups as `initial`; see [Cross-domain '
              'groups](crossdomain.md) and `results/crossdomain/`)', choices=PSI_PRIORS,
              engine=True, learner_args={CROSS_DOMAIN: 'psi_prior'}, only_when=_CROSS),
    Parameter('feature_vocabulary', str, '', "psi_prior 'correspondence' only (required "
              'there): the shared feature names, separated by commas or spaces; latent '
              'coordinate j is name j (at most latent_dim names)',
              "`psi_prior: correspondence` only (required there): the names of the shared "
              'space, separated by commas or spaces; latent coordinate `j` is name `j` (at '
              'most `latent_dim` names; a task whose `feature_names` hold another is '
              '`invalid_task`)', engine=True,
              learner_args={CROSS_DOMAIN: 'vocabulary'}, only_when=_NAMED,
              constraints='distinct names separated by commas or spaces; empty unless '
                          "psi_prior is 'correspondence'",
              readme_range='names'),
    Parameter('young_tasks', int, 0, "psi_prior 'correspondence' only: a named group is "
              'young while it has at most this many tasks; 0 = never',
              "`psi_prior: correspondence` only: a named group is young while it has at "
              'most this many tasks (its updates then re-encode its tasks); 0 = never',
              0, 10**6, engine=True, learner_args={CROSS_DOMAIN: 'young_tasks'},
              only_when=_NAMED),
    Parameter('young_alternations', int, 3, "psi_prior 'correspondence' only: "
              're-encode-and-update alternations after each update of a young group',
              "`psi_prior: correspondence` only: alternations (re-encode the group's "
              'tasks, update `Psi_g` and `L`) after each update of a young group', 0, 1000,
              engine=True, learner_args={CROSS_DOMAIN: 'young_alternations'},
              only_when=_NAMED),
    Parameter('rescale_hessian', bool, True, 'cross_domain only: rescale H by '
              '1/(alpha^T H alpha) after encoding (orig)',
              "`cross_domain` only: `H / (alpha^T H alpha)` after encoding (the original's)",
              engine=True, learner_args={CROSS_DOMAIN: 'rescale_hessian'}, only_when=_CROSS),
    Parameter('encoding', str, 'paper', "ELIRL's encoding mode (beyond the paper, "
              "results/variants/report.md): 'paper' (the paper's Taylor code), 'direct' "
              "(code from the task likelihood with L fixed; TaskFit messages refused) or "
              "'map' (alpha refitted as a MAP estimate with a prior at L s before each "
              'update); single-domain only',
              f"ELIRL's encoding mode (beyond the paper; see {_WHICH_MODE}): `paper` the "
              "paper's code from the Taylor expansion around alpha; `direct` the code "
              "minimises the task's likelihood with `L` fixed (`TaskFit` messages are "
              "refused: it needs the demonstrations); `map` each task's alpha is refitted "
              'as a MAP estimate with a prior at `L s` before its update. Single-domain '
              'only; a knowledge base keeps its mode (resuming it with another `encoding`, '
              '`prior_weight` or `map_rounds` is refused)', choices=ENCODING_MODES,
              engine=True, learner_args={ELIRL: 'encoding'}, omit_at=('paper',)),
    Parameter('prior_weight', float, 1.0, "encoding 'map' only: weight w of the prior "
              '(w/2)|alpha - L s|^2 (units of the summed NLL); 0 = the paper',
              '`encoding: map` only: weight `w` of the prior `(w/2)‖alpha − L s‖²` (units '
              "of the summed NLL); 0 is the paper's mode", 0.0, 1e9,
              engine=True, learner_args={ELIRL: 'prior_weight'}, only_when=_MAP),
    Parameter('map_rounds', int, 2, "encoding 'map' only: alternations of the code and the "
              'MAP fit per update', '`encoding: map` only: alternations of the code and the '
              'MAP fit per update', 1, 1000, engine=True, learner_args={ELIRL: 'map_rounds'},
              only_when=_MAP),
    Parameter('rho', float, 0.0, 'weight of a group lasso over the rows of L in the L step '
              '(shared feature selection, beyond the paper, results/variants/report.md); '
              '0 = the paper; single-domain only',
              'weight of a group lasso over the rows of `L` in the L step (shared feature '
              f"selection across tasks, beyond the paper; see {_WHICH_MODE}); 0 is the "
              "paper's step. Any `encoding`, single-domain only; a knowledge base keeps it "
              '(resuming with another `rho` is refused)', 0.0, 1e9,
              engine=True, learner_args={ELIRL: 'rho'}, omit_at=(0.0,)),
    Parameter('support_size', int, 0, 'each reward is the task refitted (MaxEnt IRL) on the '
              'support_size features with the largest row norms of L (the shared support; '
              'use with rho > 0; results/variants/report.md) instead of L s; 0 = the paper; '
              'needs demonstrations (TaskFit messages refused), discrete tasks, '
              'single-domain',
              "> 0: each task's reward is its MaxEnt IRL refitted on the `support_size` "
              'features with the largest row norms of `L` (the features the tasks share '
              f'most; meant with `rho` > 0, beyond the paper; see {_WHICH_MODE}) instead of '
              "`L s_t`; 0 is the paper's. `L` and the codes are the same as with 0, so the "
              "`knowledge_base` topic's `L s_t` is then not the reward: read `task_rewards` "
              "or call `get_task_reward`. Needs each task's demonstrations (`TaskFit` "
              'messages are refused with `invalid_fit`) and discrete tasks; single-domain '
              'only; a knowledge base keeps it', 0, 10**6, engine=True, omit_at=(0,)),
    Parameter('support_outside_l2', float, 0.0, 'with support_size > 0: > 0 refits each '
              'task on every feature, the L2 weight of its MaxEnt IRL on the support and this '
              'weight on the features outside it (a soft support: a feature the support '
              'missed can still carry reward); 0 = the features outside are removed',
              'with `support_size` > 0: > 0 makes the support soft. Each task is refitted on '
              'every feature, with the MaxEnt IRL prior weight `l2` on the `support_size` '
              'features of the support and this weight on the others, so a feature that the '
              'support missed can still carry reward if the demonstrations ask for it '
              '(results/support_selection/report.md; method version 3 of the confirmatory '
              f'protocol, see {_WHICH_MODE}). 0 removes the features outside the support. '
              'Needs `support_size` > 0; single-domain only; a knowledge base keeps it',
              0.0, 1e9, engine=True, omit_at=(0.0,)),
    Parameter('support_rank', str, 'basis', "with support_size > 0: how the support is "
              "ranked: 'basis' (the largest rows of L) or 'evidence' (the features with the "
              "most evidence in the tasks' own fits: each weight's Wald statistic summed over "
              'the tasks)',
              'with `support_size` > 0: how the shared support is ranked. `basis` takes the '
              '`support_size` largest rows of `L`; `evidence` the features with the most '
              "evidence in the tasks' own fits (each weight's Wald statistic under the "
              "Laplace approximation, `alpha_tj^2 / [(H_t + l2 I)^-1]_jj`, summed over the "
              'tasks; results/evidence_support/; method version 4 of the confirmatory '
              f'protocol, see {_WHICH_MODE}). Needs `support_size` > 0; single-domain only; '
              'a knowledge base keeps it', choices=SUPPORT_RANKS, engine=True,
              omit_at=('basis',)),
    Parameter('select_configuration', bool, False, 'run every ELIRL configuration of '
              'selection_grid side by side and serve the one whose bases predicted held-out '
              "demonstrations best (each new task's two folds scored before it updates any "
              'basis; issue 25); the grid replaces k, mu, lam, rho and support_size; discrete '
              'tasks, paper encoding, single-domain; off = one configuration',
              'run every ELIRL configuration of `selection_grid` on the same tasks and serve '
              "the one whose bases predict held-out demonstrations best: each new task's "
              'demonstrations are split in two folds, each fitted alone and scored on the '
              "other under every configuration's current basis and under the task's own fit "
              '(`single-task`: no configuration helps) before the task updates any basis; '
              'the lowest summed MaxEnt NLL serves (see [Configuration selection]'
              '(learner.md#configuration-selection)). The grid replaces `k`, `mu`, `lam`, '
              '`rho` and `support_size`; discrete tasks, `encoding: paper`, single-domain '
              'only; a knowledge base keeps it. Off: one configuration, exactly as without '
              'this key', engine=True, omit_at=(False,)),
    Parameter('selection_grid', str, '', "select_configuration only: the configurations, "
              "';'-separated, each a default-grid name (paper, paper-k10, paper-k10-lam0.1, "
              "support, support-r16) or 'name: k=5 mu=1 lam=0.01 rho=0 support=0'; empty = "
              'the default grid',
              '`select_configuration` only: the configurations, separated by `;`, each a name '
              'of the default grid (`paper`, `paper-k10`, `paper-k10-lam0.1`, `support`, '
              '`support-r16`) or `name: k=5 mu=1 lam=0.01 rho=0 support=0` (keys not given '
              "as `paper`'s); empty = the default grid (`elirl_ros.core.selection."
              'DEFAULT_GRID`)', engine=True, only_when=('select_configuration', True),
              constraints="entries separated by ';': a default-grid name or "
                          "'name: key=value ...' (keys k, mu, lam, rho, support)",
              readme_range='grid'),
    Parameter('solver', str, 'exact', "ELIRL's L-step solver: 'iterative' (conjugate "
              'gradients warm started from the previous L, preconditioned with an earlier '
              "Cholesky factor; the exact solve where it does not converge) or 'exact' (a "
              'Cholesky factorisation every update); the same L to 1e-9 (relative); '
              'faster from d k of about 1000; single-domain only; a knowledge base keeps the '
              'solver it was saved with',
              "how ELIRL's L step (step 5 of [the per-task update](algorithm.md#2-per-task-"
              "update)) is solved: `iterative` conjugate gradients "
              'warm started from the previous `L` and preconditioned with the Cholesky '
              'factor of an earlier update, kept in single precision when that system\'s '
              'condition number is at most 1e4, and the leading directions of the tasks '
              'added since (Woodbury; the exact solve, which refreshes that factor, '
              'where it does not converge within `solver_max_iter` iterations); `exact` a '
              'Cholesky factorisation on every update. The same `L` to 1e-9 (relative); '
              '`iterative` is faster from `d k` of about 1000 on (`benchmarks/results/lstep.md`'
              "); `exact` stays the default: no faster below that, and `encoding: map`'s "
              'refits amplify the difference over a few revisits (measured: 1e-13 grew to '
              '1e-4 when PCG stopped at 1e-12; it stops at 1e-10 now). Single-domain '
              'only; a knowledge base keeps the solver it was saved with (`exact` for those '
              'saved before this key)',
              choices=SOLVERS, engine=True, learner_args={ELIRL: 'solver'}, learned=False),
    Parameter('solver_max_iter', int, 25, "solver 'iterative' only: conjugate-gradient "
              'iterations before an update falls back to the exact solve',
              '`solver: iterative` only: conjugate-gradient iterations before an update '
              'falls back to the exact solve (counted in the `solver_fallbacks` '
              'diagnostic)', 1, 10**6, engine=True,
              learner_args={ELIRL: 'solver_max_iter'}, learned=False),
    Parameter('max_queued_messages', int, 100000, 'messages waiting for the worker before '
              'new ones are dropped (queue_overflow)', 'messages waiting for the worker '
              'before new ones are dropped (`queue_overflow`)', 1, 10**8, read_only=False,
              nodes=_BOTH),
    Parameter('diagnostics_period', float, 1.0, 'seconds between periodic /diagnostics '
              'messages', 'seconds between `/diagnostics` reports', 0.01, 3600.0,
              read_only=False, nodes=_BOTH),
    Parameter('demonstrations_durability', str, 'volatile', 'durability of the '
              "demonstrations subscription: 'volatile' (what robots publish) or "
              "'transient_local', which also receives what a transient_local publisher sent "
              'before it was discovered (ros2 bag play with config/rosbag2_play_qos.yaml) '
              'but matches no volatile publisher',
              'durability of the `demonstrations` subscription. `transient_local` also '
              'receives what a transient_local publisher sent before discovery matched it '
              '(`ros2 bag play` with the installed `config/rosbag2_play_qos.yaml`, see '
              "[Bags](bags.md)), but matches no volatile publisher (a robot's)",
              choices=DEMONSTRATION_DURABILITIES),
    Parameter('frame_id', str, 'map', 'frame of the reward_map OccupancyGrid (grid tasks)',
              'frame of the `reward_map` OccupancyGrid', read_only=False,
              constraints='a TF frame name', readme_range='TF frame name'),
    Parameter('fit_workers', int, 1, 'worker processes for the base-learner fits of one '
              'batch (different tasks in parallel; ELIRL updates stay in arrival order, so '
              'rewards do not depend on it)', 'worker processes for the MaxEnt IRL fits of '
              'one batch (different tasks in parallel); the ELIRL updates stay in arrival '
              'order, so rewards are the same for any value', 1, 256),
    Parameter('snapshot_every', int, 1000, 'with a knowledge_base: a full snapshot every '
              'this many updates, an append-only update log in between (1 = a snapshot on '
              'every update; 1000 keeps the amortised snapshot cost and the resume replay '
              'both small, see benchmarks/results/fleet.md)', 'with `knowledge_base`: a full '
              'snapshot every this many updates and a checksummed append-only update log in '
              "between (1000: the snapshot's O(T d²) cost amortised to a few ms per update, "
              'a resume replaying at most 1000 updates); 1 = a snapshot on every update',
              1, 10**9),
    Parameter('log_sync_every', int, 1, 'with a knowledge_base and snapshot_every > 1: fsync '
              'the update log after every this many records (group commit; 1 = after each); '
              'a process crash loses nothing, a power cut at most the last n - 1 updates',
              'with `knowledge_base` and `snapshot_every` > 1: fsync the update log after '
              'every this many records (group commit); a crash of the learner loses no '
              'saved update (written records are in the page cache), a power cut or kernel '
              'crash at most the last `log_sync_every` − 1 (see [Persistence and '
              'restart](persistence.md)); 1 = an fsync per update', 1, 10**6,
              engine=True, learned=False),
    Parameter('fitter_id', str, '', "put in every fit's fitter_id; empty = the node's fully "
              'qualified name', nodes=(FITTER_NODE,)),
    Parameter('state_dir', str, '', 'directory where the fitter keeps its tasks, '
              'demonstrations and published fits, and resumes from after a restart; empty = '
              'keep no state', nodes=(FITTER_NODE,),
              constraints='a directory path (created if missing), or empty'),
)

#: Every parameter, name -> :class:`Parameter`, in declaration order.
PARAMETERS: Mapping[str, Parameter] = types.MappingProxyType({p.name: p for p in _ROWS})

#: The combinations :func:`check_rules` refuses (the cross-domain learner has one
#: encoding and no row sparsity or support read-out).
RULES: Tuple[Requires, ...] = (
    Requires('encoding', 'paper', 'cross_domain', False,
             "encoding={value!r} needs the single-domain ELIRL; with cross_domain=True only "
             "encoding='paper' is available"),
    Requires('rho', 0.0, 'cross_domain', False,
             'rho={value!r} needs the single-domain ELIRL; with cross_domain=True rho must '
             'be 0'),
    Requires('support_size', 0, 'cross_domain', False,
             'support_size={value!r} needs the single-domain ELIRL; with cross_domain=True '
             'support_size must be 0'),
    Requires('select_configuration', False, 'cross_domain', False,
             'select_configuration=True needs the single-domain ELIRL; with cross_domain=True '
             'select_configuration must be false'),
)


def node_parameters(node: str) -> Dict[str, Parameter]:
    """Return the parameters ``node`` (:data:`LEARNER_NODE` / :data:`FITTER_NODE`) declares."""
    return {n: p for n, p in PARAMETERS.items() if node in p.nodes}


def engine_names() -> Tuple[str, ...]:
    """Return the names of the :class:`EngineConfig` fields, in field order."""
    return tuple(n for n, p in PARAMETERS.items() if p.engine)


def engine_default(name: str) -> Any:
    """Return the default of ``EngineConfig`` field ``name`` (:attr:`Parameter.engine_default`)."""
    return PARAMETERS[name].engine_default


def engine_values(values: Mapping[str, Any]) -> Dict[str, Any]:
    """
    Return the ``EngineConfig`` keywords among parameter values (name -> value).

    Names that are not ``EngineConfig`` fields are left out; the "none" value (0,
    '') of an optional parameter becomes None.
    """
    out: Dict[str, Any] = {}
    for name, value in values.items():
        p = PARAMETERS.get(name)
        if p is not None and p.engine:
            out[name] = None if p.optional and not value else value
    return out


def _fmt(x: Any) -> str:
    return f'{x:g}' if isinstance(x, float) else str(x)


def _rule_text(p: Parameter, given: str, boolean: str, choices: Callable[[Tuple[str, ...]], str],
               number: Callable[[Any], str], strict: str, closed: str) -> str:
    """Return a parameter's rule in words: ``given``, or made from its type and range."""
    if given:
        return given
    if p.type is bool:
        return boolean
    if p.choices:
        return choices(p.choices)
    if p.lo is None:
        return ''
    return (strict if p.strict else closed).format(name=p.name, lo=number(p.lo),
                                                   hi=number(p.hi))


def constraint_text(name: str) -> str:
    """
    Return what the nodes enforce for parameter ``name``, as ``ros2 param describe`` shows it.

    The declared ROS range is inclusive; a strict lower bound and the allowed
    strings are not expressible as a range, so the descriptor's
    ``additional_constraints`` states the whole rule, e.g. ``'lam > 0 and lam <=
    1e+09'``. Raises ``KeyError`` for an unknown name.
    """
    p = PARAMETERS[name]
    return _rule_text(p, p.constraints, 'true or false', lambda c: 'one of ' + ', '.join(c),
                      _fmt, '{name} > {lo} and {name} <= {hi}', '{lo} <= {name} <= {hi}')


def check(name: str, value: Any) -> Optional[str]:
    """
    Return why ``value`` is invalid for the node parameter ``name``, or None if it is valid.

    Checks the ROS type (an int is accepted for a float), finiteness, the
    inclusive range, a strict lower bound and the allowed strings. Unknown names
    are valid (rclpy's parameters). Used at start-up and on a runtime change.
    """
    p = PARAMETERS.get(name)
    if p is None:
        return None
    expected = p.type
    if expected is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    got = f'; got {name}={value!r}'
    if type(value) is not expected:
        return (f'parameter {name} must be of type {expected.__name__}{got} '
                f'({type(value).__name__})')
    if expected is float and not math.isfinite(value):
        return f'parameter {name} must be finite{got}'
    if p.lo is not None and not (p.lo <= value <= p.hi):
        return f'parameter {name} must be in [{p.lo}, {p.hi}]{got}'
    if p.strict and not value > p.lo:
        return f'parameter {name} must be > {_fmt(p.lo)}{got}'
    if p.choices and value not in p.choices:
        return f'parameter {name} must be one of {list(p.choices)}{got}'
    return None


def config_error(name: str, value: Any) -> Optional[str]:
    """
    Return why ``value`` is invalid for the ``EngineConfig`` field ``name``, or None.

    Python types rather than ROS ones (numpy integers and bools, any real number
    for a float); None for an optional field; a value given for an optional
    field must not be its "none" one (``vi_tol > 0``, ``n_sampled >= 1``).
    """
    p = PARAMETERS[name]
    got = f'; got {name}={value!r}'
    if p.optional and value is None:
        return None
    strict = p.strict or p.optional
    if p.type is bool:
        ok = isinstance(value, (bool, np.bool_))
        return None if ok else f'{name} must be a bool{got}'
    if p.type is int:
        lo = None if p.lo is None else (p.lo + 1 if strict else p.lo)
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or (
                lo is not None and int(value) < lo):
            return f'{name} must be an integer >= {lo}{got}'
        if p.hi is not None and int(value) > p.hi:
            return f'{name} must be an integer <= {p.hi}{got}'
        return None
    if p.type is float:
        ok = not isinstance(value, bool) and isinstance(value, numbers.Real) and \
            math.isfinite(value)
        if not ok or (p.lo is not None and (value <= p.lo if strict else value < p.lo)):
            return f'{name} must be a finite number {">" if strict else ">="} {_fmt(p.lo)}{got}'
        if p.hi is not None and value > p.hi:
            return f'{name} must be a finite number <= {_fmt(p.hi)}{got}'
        return None
    if p.choices:
        if value in p.choices:
            return None
        quoted = [repr(c) for c in p.choices]
        allowed = (' or '.join(quoted) if len(quoted) == 2 else
                   'one of ' + ', '.join(quoted))
        return f'{name} must be {allowed}{got}'
    ok = isinstance(value, (str, os.PathLike))
    return None if ok else f'{name} must be a str{got}'


def check_rules(values: Mapping[str, Any]) -> Optional[str]:
    """
    Return the message of the first of :data:`RULES` that ``values`` break, or None.

    Then the vocabulary's: ``feature_vocabulary`` is given exactly when
    ``psi_prior`` is ``'correspondence'``, and holds distinct names.
    """
    for rule in RULES:
        err = rule.error(values)
        if err:
            return err
    if 'feature_vocabulary' not in values or 'psi_prior' not in values:
        return None
    vocab = vocabulary_names(values['feature_vocabulary'])
    named = values['psi_prior'] == 'correspondence'
    if named and not vocab:
        return ("psi_prior='correspondence' needs feature_vocabulary (the shared feature "
                'names, separated by commas or spaces); got none')
    if vocab and not named:
        return (f'feature_vocabulary ({len(vocab)} names) is used only with '
                f"psi_prior='correspondence'; got psi_prior={values['psi_prior']!r}")
    if len(set(vocab)) != len(vocab):
        dups = sorted(n for n in set(vocab) if vocab.count(n) > 1)
        return f'feature_vocabulary must hold distinct names; duplicated: {dups[:10]}'
    if named and len(vocab) > values.get('latent_dim', len(vocab)):
        return (f'feature_vocabulary has {len(vocab)} names, more than latent_dim='
                f"{values['latent_dim']} (one latent coordinate per name)")
    return None


def vocabulary_names(text: Any) -> Tuple[str, ...]:
    """Split a ``feature_vocabulary`` string at commas and whitespace (None, '': ``()``)."""
    if not text:
        return ()
    return tuple(n for n in str(text).replace(',', ' ').split() if n)


def check_config(config: 'EngineConfig') -> None:
    """
    Check every field of ``config``, then the combinations (:func:`check_rules`).

    Raises
    ------
    ValueError
        With the first reason (``'k must be an integer >= 1; got k=0'``).

    """
    values = vars(config)
    for name in engine_names():
        err = config_error(name, values[name])
        if err:
            raise ValueError(err)
    err = check_rules(values) or _support_error(values) or _grid_error(values)
    if err:
        raise ValueError(err)


def _support_error(values: Mapping[str, Any]) -> Optional[str]:
    """Return why ``support_outside_l2`` or ``support_rank`` is refused (no support), or None."""
    outside = values.get('support_outside_l2', 0.0)
    if outside and not values.get('support_size', 0):
        return (f'support_outside_l2={outside!r} softens the shared support, which needs '
                'support_size > 0; got support_size=0')
    rank = values.get('support_rank', 'basis')
    if rank != 'basis' and not values.get('support_size', 0):
        return (f'support_rank={rank!r} ranks the shared support, which needs '
                'support_size > 0; got support_size=0')
    return None


def _grid_error(values: Mapping[str, Any]) -> Optional[str]:
    """
    Return why ``select_configuration`` / ``selection_grid`` are refused, or None.

    The grid is given only with selection on, and parses
    (:func:`elirl_ros.core.lifelong.selecting.parse_grid`); with selection on,
    ``encoding`` is ``'paper'`` and ``rho``, ``support_size`` are 0 (each
    configuration of the grid has its own).
    """
    grid = values.get('selection_grid', '')
    if not values.get('select_configuration', False):
        return (f'selection_grid is used only with select_configuration=True; got '
                f'selection_grid={grid!r}') if grid else None
    if values.get('encoding', 'paper') != 'paper':
        return ("select_configuration=True runs the paper's encoding in every "
                f"configuration; encoding must be 'paper', got encoding={values['encoding']!r}")
    for name in ('rho', 'support_size'):
        if values.get(name, 0):
            return (f'select_configuration=True takes {name} from each configuration of '
                    f'selection_grid; {name} must be 0, got {name}={values[name]!r}')
    from elirl_ros.core.lifelong.selecting import parse_grid   # the learning code, on use
    try:
        parse_grid(grid)
    except ValueError as exc:
        return str(exc)
    return None


def learning_params(config: 'EngineConfig') -> Dict[str, Any]:
    """
    Return the fields of ``config`` that determine what is learned (checked on resume).

    The :attr:`Parameter.learned` fields, each left out at its
    :attr:`Parameter.omit_at` values and unless its :attr:`Parameter.only_when`
    holds: a single-domain paper-mode config has exactly the keys of the engine
    before the cross-domain and encoding modes existed, so its knowledge bases
    still resume, and one learned in another mode does not resume under other
    settings.
    """
    values = vars(config)
    out: Dict[str, Any] = {}
    for name in engine_names():
        p, value = PARAMETERS[name], values[name]
        if not p.learned or value in p.omit_at:
            continue
        if p.only_when is not None and values[p.only_when[0]] != p.only_when[1]:
            continue
        out[name] = value
    return out


def learner_kwargs(config: 'EngineConfig', learner: str) -> Dict[str, Any]:
    """
    Return the constructor keywords of lifelong ``learner`` from ``config``.

    ``learner`` is :data:`ELIRL` (``ELIRL(**kwargs)``) or :data:`CROSS_DOMAIN`
    (``CrossDomainELIRL(**kwargs)``); each parameter with ``learner`` in its
    :attr:`Parameter.learner_args` gives one keyword (e.g. ``lam`` becomes
    ``basis_ridge`` of the cross-domain learner).
    """
    if learner not in LEARNERS:
        raise ValueError(f'learner must be one of {list(LEARNERS)}; got {learner!r}')
    out = {p.learner_args[learner]: getattr(config, p.name)
           for p in PARAMETERS.values() if learner in p.learner_args}
    if 'vocabulary' in out:
        out['vocabulary'] = vocabulary_names(out['vocabulary'])
    return out


def _readme_number(x: Any) -> str:
    return f'{float(x):g}'.replace('e+0', 'e').replace('e+', 'e')


def _readme_default(p: Parameter) -> str:
    if p.type is bool:
        return 'true' if p.default else 'false'
    if p.type is str:
        return f'`{p.default}`' if p.default else "`''`"
    if p.type is float:
        return repr(p.default).replace('e-0', 'e-')
    return str(p.default)


def _readme_range(p: Parameter) -> str:
    return _rule_text(p, p.readme_range, 'bool', lambda c: ', '.join(f'`{x}`' for x in c),
                      _readme_number, '> {lo}, ≤ {hi}', '{lo} .. {hi}')


def markdown_table(node: str = LEARNER_NODE) -> str:
    """
    Return the docs' table of ``node``'s parameters (Markdown, one row a parameter).

    Columns: name, default, range, meaning (:attr:`Parameter.readme`, prefixed
    ``runtime-settable:`` for a parameter that is not read-only).
    """
    lines = ['| name | default | range | meaning |', '|---|---|---|---|']
    for p in node_parameters(node).values():
        meaning = p.readme or p.help
        if not p.read_only:
            meaning = 'runtime-settable: ' + meaning
        lines.append(f'| `{p.name}` | {_readme_default(p)} | {_readme_range(p)} | {meaning} |')
    return '\n'.join(lines) + '\n'
