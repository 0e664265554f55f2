# Parallel-jaw gripper state (Robotiq 2F-85 style).
std_msgs/Header header
float64 opening_m                 # distance between the pads
float64 velocity_m_s
float64 commanded_opening_m
float64 force_n                   # grip force, 0 when unknown
bool object_detected              # fingers stopped before reaching the command
