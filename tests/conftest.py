"""Shared test set-up: Hypothesis derandomized (the same examples on every run and in CI),
and `tests/` on the import path for the helper modules (`shared_data`, `sim_worlds`)."""

from __future__ import annotations

from hypothesis import settings

# derandomize: examples come from a fixed seed per test, so a run is reproducible and a CI
# failure shows up locally; no example database (xdist workers would share it).
settings.register_profile("linslam", derandomize=True, database=None, deadline=None)
settings.load_profile("linslam")
