# H future actions predicted at header.stamp, dt_s apart.
std_msgs/Header header
float64 dt_s
uint32 horizon
uint32 action_dim
string[] action_names             # one per action dimension
float64[] actions                 # row-major, horizon x action_dim
int32[] skill_codes               # residual-VQ indices chosen by the skill prior, coarse first
