"""The ROS side: the optimizer node, the live-loop client and the action/service clients."""
