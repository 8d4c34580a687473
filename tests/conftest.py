"""Test-wide environment: keep ROS 2 discovery on this machine, one domain per test process."""
import os
import tempfile

# Set before anything imports rclpy: default discovery multicasts out of the machine.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_LOG_DIR", os.path.join(tempfile.gettempdir(), "iiwa_stiffness_ros_log"))
# A distinct domain per test process (pytest-xdist workers or parallel CI jobs).
os.environ.setdefault("ROS_DOMAIN_ID", str(20 + os.getpid() % 80))
