"""Inverse kinematics of the KUKA LBR iiwa 14 R820 (NR, LM, BFGS) and the real-time IK node."""
