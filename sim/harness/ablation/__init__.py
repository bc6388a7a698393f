"""Ablation sweeps: grid, cells, executors, resume, results."""
