# A motion target for the driver's motion layer (Ruckig + safety limits), plus a gripper command.
# The driver holds the last valid target and stops the arm if no target arrives for 100 ms.
uint8 MODE_JOINTS=0
uint8 MODE_TCP_POSE=1
uint8 MODE_TCP_TWIST=2
uint8 MODE_STOP=3
uint8 MODE_GRIPPER_ONLY=4
std_msgs/Header header            # stamp: when the command was issued; frame_id: base_link
uint8 mode
string[] joint_names              # MODE_JOINTS: names of joint_positions (empty: driver order)
float64[] joint_positions         # MODE_JOINTS: rad
geometry_msgs/Pose tcp_pose       # MODE_TCP_POSE: base_link_from_tcp
geometry_msgs/Twist tcp_twist     # MODE_TCP_TWIST: TCP velocity in base_link, m/s and rad/s
bool has_gripper                  # whether gripper_opening_m is a command
float64 gripper_opening_m         # 0 closed .. 0.085 open
string source                     # sending app: teleop/keyboard, expert, policy, ...
