"""Simulated iiwa with an FRI-like session, safety layer and a human-limb impedance model."""
