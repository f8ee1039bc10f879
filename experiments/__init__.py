"""Experiments over many runs: delay sweeps (``fdi sweep``) on real processes or in the simulator."""
