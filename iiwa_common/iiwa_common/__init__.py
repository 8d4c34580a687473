"""The layer the iiwa packages share.

Kinematics, CDR, ROS plumbing, real-time scheduling, parameters and the cyclic-node base; no
executables.
"""
