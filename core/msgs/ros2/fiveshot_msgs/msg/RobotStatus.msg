# Driver health, published at a few Hz.
std_msgs/Header header
string robot_model                # ur3, ur3e
string driver                     # sim, ros2
string motion_state               # tracking, stopping, holding
bool motion_enabled               # false while the driver refuses targets
bool program_running              # hardware: External Control running; sim: true
string safety_mode                # NORMAL, PROTECTIVE_STOP, ...
float64 speed_scaling             # 0..1
float64 real_time_factor          # sim: simulated seconds per wall second; hardware: 1
