# fieldeval_msgs/msg/ValveCommand
# The valve states that the on-board spray controller commanded, published on every change.
# header.stamp: the time the command was issued (ROS time).
# open: one entry per nozzle, in boom order (index 0 = smallest lateral x, i.e. leftmost
#       when looking in the direction of travel); true = open commanded.
std_msgs/Header header
bool[] open
