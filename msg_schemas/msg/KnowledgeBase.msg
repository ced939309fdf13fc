# The shared knowledge base. Published latched (transient_local, depth 1).

std_msgs/Header header
uint32 rows                 # d: rows of L (the shared feature dimension)
uint32 cols                 # k: columns of L (latent components)
float64[] basis             # L, shape (rows, cols), row-major
string[] task_ids           # tasks known to the learner, in arrival order
float64[] codes             # s_t of each task, shape (len(task_ids), cols), row-major
uint32 num_tasks_trained    # T: distinct tasks that have updated L
uint64 version              # learner update counter
elirl_msgs/GroupProjection[] projections  # Psi_g per group (cross-domain); empty for one domain
