"""Helpers for tests and benchmarks, not for applications: the arm written for other
simulators (MuJoCo, Pinocchio) to check ours against. They need the ``test`` or ``bench``
extras."""
