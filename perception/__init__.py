"""perception: the SurgLAT attention tracker (PyTorch)."""
