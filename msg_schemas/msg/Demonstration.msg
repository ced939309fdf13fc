# One demonstrated trajectory of one task. Matrices are flattened row-major.

uint8 KIND_DISCRETE = 0
uint8 KIND_CONTINUOUS = 1

std_msgs/Header header      # stamp: when the demonstration was recorded
string task_id              # the task it demonstrates (see TaskDescription.task_id)
uint8 kind                  # must match the task's kind

# ---- discrete (kind == KIND_DISCRETE) ----
uint32[] states             # s_0 .. s_{T-1}, length T >= 1, each < num_states
uint32[] actions            # a_0 .. a_{T-1}, length T (a_t is taken in s_t), each < num_actions

# ---- continuous (kind == KIND_CONTINUOUS) ----
uint32 state_dim            # must equal the task's state_dim
uint32 action_dim           # must equal the task's action_dim
float64[] state_sequence    # x_0 .. x_{T-1}, shape (T, state_dim), row-major; x_0 is the start
float64[] action_sequence   # u_0 .. u_{T-1}, shape (T, action_dim), row-major
