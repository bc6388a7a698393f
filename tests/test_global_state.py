"""Library code leaves process-wide state as it found it: cvxopt's CHOLMOD options, the
matplotlib backend (no pyplot), the environment."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from linslam.sparse import SparseCholesky

ROOT = Path(__file__).resolve().parents[1]


def test_factorisations_leave_the_cholmod_options_as_the_caller_set_them():
    import cvxopt.cholmod

    laplacian = sp.diags([-np.ones(9), 2.0 * np.ones(10), -np.ones(9)], [-1, 0, 1]).tocsc()
    normal = laplacian + sp.eye(10)
    saved = dict(cvxopt.cholmod.options)
    try:
        cvxopt.cholmod.options.clear()
        cvxopt.cholmod.options.update({"postorder": False, "nmethods": 1})
        for simplicial in (False, True):
            lower = sp.tril(normal).tocoo()
            factor = SparseCholesky(lower.row, lower.col, lower.data, 10, "test", simplicial)
            x = factor.solve(np.ones(10))
            factor.refactor(2.0 * lower.data)
            np.testing.assert_allclose(normal @ x, np.ones(10), atol=1e-12)
            assert cvxopt.cholmod.options == {"postorder": False, "nmethods": 1}
    finally:
        cvxopt.cholmod.options.clear()
        cvxopt.cholmod.options.update(saved)


def test_the_figures_are_drawn_without_pyplot_or_a_forced_backend(tmp_path):
    # In a fresh interpreter: importing the plotting modules and drawing a results figure
    # must neither load pyplot nor choose a backend for the caller.
    code = f"""
import json, sys
import matplotlib
before = dict.__getitem__(matplotlib.rcParams, "backend")
import sim.harness.plots
from sim.harness.ablation.results import write_results
paths = write_results({str(tmp_path)!r}, [])
print(json.dumps({{
    "pyplot": "matplotlib.pyplot" in sys.modules,
    "same_backend": dict.__getitem__(matplotlib.rcParams, "backend") == before,
    "png": paths[2].read_bytes()[:4] == b"\\x89PNG",
}}))
"""
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout.strip().splitlines()[-1]) == {
        "pyplot": False,
        "same_backend": True,
        "png": True,
    }
