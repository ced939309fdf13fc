# One task for the lifelong learner: its MDP (discrete tasks) or its dynamics and
# feature family (continuous tasks). Publish on a transient_local, reliable topic
# so that a learner started late still receives every description.
#
# Matrices are flattened row-major (C order); shapes are given per field.

uint8 KIND_DISCRETE = 0     # tabular MDP, MaxEnt IRL base learner
uint8 KIND_CONTINUOUS = 1   # deterministic continuous dynamics, AME-IRL base learner

std_msgs/Header header      # stamp: when the description was made
string task_id              # unique task id (non-empty); a re-sent description must be identical
string group_id             # domain/group g for cross-domain transfer; tasks of one group share
                            # the feature space (dimension d_g). Empty = the default group.
uint8 kind                  # KIND_DISCRETE or KIND_CONTINUOUS

# ---- discrete tasks (kind == KIND_DISCRETE) ----
uint32 num_states           # |S| >= 1
uint32 num_actions          # |A| >= 1
uint32 feature_dim          # d_g: columns of `features`, bias column included (the sender adds it)
float64[] features          # state features F, shape (num_states, feature_dim), row-major;
                            # row s is phi(s), reward r(s) = phi(s)^T theta (unitless)
uint32[] transition_rows    # sparse P, length nnz: row index s * num_actions + a
uint32[] transition_cols    # length nnz: next state s'
float64[] transition_probs  # length nnz: P(s' | s, a) in [0, 1]; every (s, a) row sums to 1
                            # (duplicate (row, col) entries are summed)
float64 discount            # gamma in (0, 1) for an infinite-horizon task; 0 when horizon > 0
uint32 horizon              # H >= 1 for a finite-horizon task (maximum causal entropy); 0 when
                            # discount > 0. Exactly one of discount / horizon is set.

# ---- continuous tasks (kind == KIND_CONTINUOUS) ----
uint32 state_dim            # dimension of x
uint32 action_dim           # dimension of u
string dynamics             # dynamics family by name, e.g. "point_mass", "double_integrator"
float64[] dynamics_params   # the family's parameters (e.g. [dt, mass]); meaning set by the family
string feature_family       # feature family by name, e.g. "gaussian_bumps"
float64[] feature_params    # the family's parameters (e.g. bump centres and widths, flattened)

# Grid geometry (optional; discrete tasks). When grid_width * grid_height == num_states,
# the states are the cells of a grid: state s is the cell at column x = s % grid_width,
# row y = s // grid_width (row-major from the origin, x fastest: nav_msgs/OccupancyGrid's
# order), and the learner publishes the task's reward as a map (reward_map). 0 (the
# default) = not a grid; every message without these fields stays valid.
uint32 grid_width           # cells along x
uint32 grid_height          # cells along y
float64 grid_resolution     # metres per cell; 0 = 1.0
float64 grid_origin_x       # map-frame position of the corner of cell (0, 0), metres
float64 grid_origin_y

# Feature names (optional; both kinds). One name per feature column, feature_dim names,
# distinct and non-empty, e.g. "outer2_d3" = "within distance 3 of outer colour 2": what
# each feature means, so that a cross-domain learner with psi_prior "correspondence" maps
# the group's features into its shared vocabulary (feature_vocabulary) and centres the
# group's Psi_g on that map. The first task of a group names the group; a later task of it
# sends no names or the same ones. Empty (the default) = unnamed; every message without
# this field stays valid.
string[] feature_names
