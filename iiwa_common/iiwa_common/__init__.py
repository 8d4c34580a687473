"""The layer the iiwa packages share: kinematics, CDR, ROS plumbing, real-time scheduling,
parameters and the cyclic-node base. No executables.
"""
