# One base-learner fit of one task (spec 2 step 2), made where the demonstrations are
# (the `fitter` executable, e.g. in a robot's namespace) and sent to the lifelong
# learner, which checks it and does only the ELIRL update for it (spec 2 steps 3-6).
# Matrices are flattened row-major (C order).

std_msgs/Header header      # stamp: when the fit was made
string task_id              # the task it fits (see TaskDescription.task_id)
string group_id             # the task's group (as in its description)
string base_learner         # what fitted it and how, e.g. "MaxEntIRL(hessian=covariance)"; the learner
                            # accepts only fits of the base learner it is configured with
float64[] alpha             # single-task optimum alpha_t on ALL the task's demonstrations, length d
float64[] hessian           # per-demonstration Hessian at alpha_t, shape (d, d), row-major;
                            # symmetric positive semi-definite, finite
uint32 num_demonstrations   # n_t: demonstrations the fit rests on (>= 1)
float64 nll                 # base-learner negative log-likelihood at alpha_t (nats)
bool converged              # whether the base learner converged
string fitter_id            # who fitted it (the fitter node's fully qualified name)
string task_digest          # SHA-256 (64 hex digits) of the task description the fit used
                            # (elirl_ros.engine.fits.task_digest: canonical TaskSpec bytes);
                            # the learner rejects a fit whose digest differs from its task's
