# Cross-domain groups (the paper's Appendix C): tasks of different feature spaces share one
# latent basis L through each group's projection Psi_g. Used with the multi-group sample
# bag bags/crossdomain_sample.mcap (docs/crossdomain.md); every other
# parameter keeps its default (config/learner.yaml, the parameter table).
/**:
  ros__parameters:
    cross_domain: true
    k: 3
    latent_dim: 6
    mu: 0.1
    psi_prior: initial
