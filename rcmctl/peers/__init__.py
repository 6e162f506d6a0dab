"""Peer solvers driven through the controller's loop (same `step(q, lam) -> Command`)."""
