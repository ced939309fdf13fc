# Parameters of the ELIRL learner node for continuous tasks (AME-IRL, spec 4), e.g. the
# sample bag bags/navigation_sample.mcap:
#   ros2 run elirl_ros learner --ros-args --params-file config/learner_continuous.yaml
#   python -m elirl_ros.bag learn bags/navigation_sample.mcap --config config/learner_continuous.yaml
# One learner holds one feature space, so continuous tasks get their own learner. The
# ELIRL values are those of the navigation experiment (results/navigation/), where
# ELIRL transfers; the AME-IRL base learner uses the covariance Hessian (the
# continuous default, elirl_ros.engine.kinds.CONTINUOUS_HESSIAN) and l2, max_iter and
# seed from here; `hessian` and `tol` below only concern discrete (MaxEnt IRL) tasks.
# The key /** applies the values to the learner under any namespace and node name
# (ros2 launch ... namespace:=cont, -r __ns:=/robot1), as in config/learner.yaml.
/**:
  ros__parameters:
    k: 4                      # latent dimension: columns of the shared basis L
    mu: 0.1                   # lasso weight on the codes s_t
    lam: 0.1                  # ridge weight on L (> 0)
    seed: 0
    init_with_first_k: true
    hessian: covariance       # MaxEnt IRL only
    l2: 0.01                  # AME-IRL L2 prior weight
    tol: 1.0e-09              # MaxEnt IRL only
    max_iter: 500             # AME-IRL L-BFGS iteration cap
    warm_start: true
    max_buffered_demos: 1000
    max_queued_messages: 100000
    diagnostics_period: 1.0
