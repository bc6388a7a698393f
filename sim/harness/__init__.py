"""The evaluation harness: the experiment loop, baselines, metrics, run folders, ablations."""
