# What the lifelong learner currently believes one task rewards.
# Published on task_rewards (latched: transient_local, depth 1) after each update, for
# the refit task(s) only, at the new version; every task's current theta_t = L s_t
# follows from the KnowledgeBase message, and get_task_reward answers with one.

std_msgs/Header header      # stamp: when this estimate was computed
string task_id
string group_id             # the task's group (cross-domain transfer); empty = default group
float64[] theta             # reward parameters theta_t = L s_t (or Psi_g L s_t), length d_g
float64[] code              # sparse code s_t, length k
float64[] alpha             # single-task base-learner optimum alpha_t, length d_g
uint32 num_demonstrations   # n_t: demonstrations the task's fit rests on
uint64 version              # learner update counter (increments on every update of L)
bool converged              # whether the base learner's fit converged
float64 nll                 # base-learner negative log-likelihood at alpha_t (nats)
