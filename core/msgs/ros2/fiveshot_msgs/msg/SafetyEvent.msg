# A safety rule fired in the driver's motion layer.
uint8 REJECTED=0                  # the target was refused; the arm keeps the last valid one
uint8 STOPPED=1                   # the arm performed a controlled stop and holds
std_msgs/Header header
string rule                       # out_of_limit, workspace, below_floor, non_finite, ik, watchdog, ...
string message                    # human-readable explanation
string joint                      # joint or axis concerned, empty if none
float64 value
float64 limit
uint8 action
