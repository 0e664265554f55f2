# Recording control, published by teleop (or the expert / policy runner) for the recorder.
uint8 START=0
uint8 END_SUCCESS=1
uint8 END_FAILURE=2
uint8 DISCARD=3
uint8 NEXT_TASK=4
uint8 QUIT=5
std_msgs/Header header
uint8 kind
uint32 episode_index
string task_id
string instruction
uint64 seed                       # scene seed (simulation), 0 on hardware
string tier                       # layout tier of the simulated scene (paper, wide), empty on hardware
string operator_name
string note
