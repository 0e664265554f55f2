# Where a policy's task-aware encoder looked for the observation at header.stamp: the
# softmax attention of each instruction query over every camera's rows x cols visual tokens
# (token (r, c) covers that cell of the camera image, row 0 at the top).
std_msgs/Header header
string[] cameras                  # camera names, in weight order
uint32 queries
uint32 rows
uint32 cols
float32[] weights                 # [camera][query][row][col]; each query sums to 1 over all cameras
