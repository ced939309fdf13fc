# Per-group projection Psi_g for cross-domain transfer: theta_t = Psi_g L s_t.

string group_id
uint32 rows                 # d_g
uint32 cols                 # d (rows of L)
float64[] data              # Psi_g, shape (rows, cols), row-major
