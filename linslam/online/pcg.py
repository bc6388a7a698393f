"""Preconditioned conjugate gradients for the online stages' SPD systems.

One loop for every caller: the positions with current weights (`linslam.online.linear`)
and the GPS stages (`linslam.online.gps`). Unknowns are arrays of any shape, real or
complex; inner products are real parts of `vdot`, so a complex vector is the real one of
its (Re, Im) pairs.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray


def _dot(a: NDArray, b: NDArray) -> float:
    return float(np.vdot(a, b).real)


def preconditioned_cg(
    apply: Callable[[NDArray], NDArray],
    precondition: Callable[[NDArray], NDArray],
    b: NDArray,
    x: NDArray,
    tolerance: float,
    max_iterations: int,
    scale: float | None = None,
) -> tuple[NDArray, bool, int]:
    """Solve `A x = b` from the start `x` (not modified).

    Stops when the preconditioned residual `rᵀ M⁻¹ r` is below `tolerance²` times `scale`
    (None: the solution's energy `|xᵀ b|`, re-evaluated as `x` improves), or after
    `max_iterations`. Returns the solution, whether the tolerance was met, and the
    iterations taken.
    """
    r = b - apply(x)
    z = precondition(r)
    rz = _dot(r, z)
    p = z
    iterations = 0
    while rz > tolerance**2 * (abs(_dot(x, b)) if scale is None else scale):
        if iterations == max_iterations:
            return x, False, iterations
        Ap = apply(p)
        alpha = rz / _dot(p, Ap)
        x = x + alpha * p
        r = r - alpha * Ap
        z = precondition(r)
        rz_new = _dot(r, z)
        p = z + (rz_new / rz) * p
        rz = rz_new
        iterations += 1
    return x, True, iterations
