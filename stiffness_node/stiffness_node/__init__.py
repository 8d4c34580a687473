"""Perturbation signal, bag recorder and frequency-domain endpoint impedance of the human arm."""
