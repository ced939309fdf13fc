# Parameters of the ELIRL learner node (elirl_learner):
#   ros2 run elirl_ros learner --ros-args --params-file config/learner.yaml
# (installed to share/elirl_ros/config/learner.yaml). Engine keys use the names of
# elirl_ros.engine.EngineConfig, so the same file configures offline learning:
#   python -m elirl_ros.bag learn BAG.mcap --config config/learner.yaml
# Learning parameters are read-only at runtime (a knowledge base is tied to them).
# Override single values with -p, e.g. --ros-args --params-file config/learner.yaml -p k:=3;
# an invalid value (type or range, see PARAMETERS in elirl_ros/engine/parameters.py and the
# parameter table in docs/parameters.md) makes the learner exit with status 2 and says why.
# Live rewards equal offline learning's bit for bit only with the same BLAS threading in
# both processes: set OPENBLAS_NUM_THREADS (e.g. 1) the same way for each.
# The key /** applies the values to the learner under any namespace and node name
# (-r __ns:=/robot1, a launch file's namespace). A key the learner does not declare
# (a typo such as hesian) is ignored with a WARN naming the closest parameter.
/**:
  ros__parameters:
    # ELIRL (spec 1, 2)
    k: 5                      # latent dimension: columns of the shared basis L
    mu: 1.0                   # lasso weight on the codes s_t
    lam: 0.01                 # ridge weight on L (> 0)
    seed: 0                   # ELIRL's generator (L initialisation, column re-draws)
    init_with_first_k: true   # one-hot codes for the first k tasks
    # MaxEnt IRL base learner (spec 3)
    # covariance: ELIRL transfers with it; with exact it does not (results/README.md)
    hessian: covariance       # exact | covariance | sampled | identity (spec 3.3)
    l2: 0.01                  # L2 prior weight
    tol: 1.0e-09              # relative tolerance (> 0)
    max_iter: 500             # L-BFGS iteration cap
    warm_start: true          # refit from the task's previous alpha
    # vi_tol: 1.0e-10         # soft value-iteration tolerance (omit / 0 = default)
    # n_sampled: 100          # rollouts for hessian: sampled (omit / 0 = default)
    # Cross-domain transfer (spec 5, Appendix C): groups (TaskDescription.group_id) of
    # different feature dimensions share L through per-group projections Psi_g
    cross_domain: false       # off: one ELIRL basis, as without these keys
    latent_dim: 5             # cross_domain only: rows d of L
    psi_ridge: 0.01           # cross_domain only: ridge on each Psi_g (> 0)
    psi_prior: zero           # cross_domain only: zero (spec C.1) | initial | correspondence
    # correspondence only (docs/crossdomain.md): the shared feature names that
    # TaskDescription.feature_names refer to, separated by commas or spaces (required there)
    feature_vocabulary: ''
    young_tasks: 0            # correspondence only: a named group is young up to this many tasks
    young_alternations: 3     # correspondence only: re-encode / update alternations when young
    rescale_hessian: true     # cross_domain only: H / (alpha^T H alpha) after encoding
    # ELIRL's encoding mode (beyond the paper; which to use: docs/parameters.md, "Which
    # encoding mode to use"; numbers in results/variants/report.md). A knowledge base keeps its mode:
    # resuming it with another encoding / prior_weight / map_rounds is refused.
    encoding: paper           # paper | direct | map
    prior_weight: 1.0         # map only: weight of the prior at L s on alpha (>= 0; 0 = paper)
    map_rounds: 2             # map only: code / MAP-fit alternations per update (>= 1)
    rho: 0.0                  # group lasso on the rows of L (shared feature selection; 0 = paper)
    support_size: 0           # > 0: rewards refitted on the top rows of L (with rho > 0; 0 = paper)
    # Configuration selection (docs/learner.md, "Configuration selection"): run a grid
    # of ELIRL configurations side by side and serve the one whose bases predict held-out
    # demonstrations best; selection_grid '' = the default grid (k, mu, lam, rho and
    # support_size then come from each configuration).
    select_configuration: false
    selection_grid: ''
    # Buffers
    max_buffered_demos: 1000  # demonstrations held for tasks not described yet
    max_queued_messages: 100000   # messages waiting for the worker (runtime-settable)
    # Persistence: a directory; omit or '' for none. Every update is saved atomically
    # and a restarted learner resumes from it (exactly).
    # knowledge_base: /var/lib/elirl/kb
    # snapshot_every (default 1000): a full snapshot every n updates, one checksummed
    # log record per update in between (O(d^2) bytes). A snapshot costs O(T d^2)
    # (about 6 s at 10,000 tasks, d = 50); a resume replays up to n updates (about
    # 10 ms each at d = 50, 40 ms at d = 218). 1 = a snapshot on every update.
    # snapshot_every: 1000
    # Parallel base-learner fits: worker processes for the tasks of one batch (ELIRL
    # updates stay in arrival order: rewards are the same for any value)
    fit_workers: 1
    # Reporting (runtime-settable)
    diagnostics_period: 1.0   # seconds between /diagnostics reports
