# The skill a policy's skill prior chose for the observation at header.stamp (the stamp of
# the action chunk it conditioned).
std_msgs/Header header
int32[] codes                     # residual-VQ indices, coarse first
float32[] probabilities           # the prior's probability of each code (level n given the codes before it), 0-1
