"""The map's scale from the seed's quartic (§3).

With the anchors `p_1 = 0`, `p_2 = x`, every position is affine in `x`: `p_i = a_i x + b_i`.
The scale minimises `J(x) = Σ (ρ'_ij² - ρ_ij²)²` over the constraints, where `ρ'_ij` is the
solved distance and `ρ_ij` the measured one. `J` is a quartic; its stationary points are the
real roots of the cubic `J'(x)`, and the minimum is the root with `J'' > 0` and least `J`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray


def quartic_coefficients(
    a: NDArray[np.complex128], b: NDArray[np.complex128], rho: NDArray[np.float64]
) -> NDArray[np.float64]:
    """`[A, B, C, D, E]` of `J(x) = A x⁴ + B x³ + C x² + D x + E` (§3).

    Args:
        a, b: `(M,)` complex differences `a_i - a_j`, `b_i - b_j` of each constraint's ends.
        rho: `(M,)` measured lengths `ρ_ij`.
    """
    alpha = np.abs(a) ** 2  # coefficient of x² in ρ'²
    beta = 2.0 * np.real(a * np.conj(b))  # of x
    gamma = np.abs(b) ** 2 - rho**2  # constant, minus the measured ρ²
    return np.array(
        [
            np.sum(alpha**2),
            np.sum(2.0 * alpha * beta),
            np.sum(beta**2 + 2.0 * alpha * gamma),
            np.sum(2.0 * beta * gamma),
            np.sum(gamma**2),
        ]
    )


def cubic_real_roots(c3: float, c2: float, c1: float, c0: float) -> NDArray[np.float64]:
    """Real roots of `c3 x³ + c2 x² + c1 x + c0` by the cubic formula (Cardano / Viète)."""
    if c3 == 0.0:
        if c2 == 0.0:
            return np.array([-c0 / c1]) if c1 != 0.0 else np.zeros(0)
        disc = c1 * c1 - 4.0 * c2 * c0
        if disc < 0.0:
            return np.zeros(0)
        s = math.sqrt(disc)
        return np.array([(-c1 - s) / (2.0 * c2), (-c1 + s) / (2.0 * c2)])
    # Depressed cubic t³ + p t + q = 0 with x = t - c2 / (3 c3).
    b, c, d = c2 / c3, c1 / c3, c0 / c3
    shift = b / 3.0
    p = c - b * b / 3.0
    q = 2.0 * b**3 / 27.0 - b * c / 3.0 + d
    disc = (q / 2.0) ** 2 + (p / 3.0) ** 3
    if disc > 0.0:  # one real root (Cardano)
        s = math.sqrt(disc)
        t = math.copysign(abs(-q / 2.0 + s) ** (1 / 3), -q / 2.0 + s) + math.copysign(
            abs(-q / 2.0 - s) ** (1 / 3), -q / 2.0 - s
        )
        return np.array([t - shift])
    if p == 0.0:  # triple root
        return np.array([-shift])
    # Three real roots (Viète's trigonometric form avoids complex arithmetic).
    r = 2.0 * math.sqrt(-p / 3.0)
    arg = np.clip(3.0 * q / (p * r), -1.0, 1.0)
    phi = math.acos(arg) / 3.0
    return np.array([r * math.cos(phi - 2.0 * math.pi * m / 3.0) for m in range(3)]) - shift


def scale_from_quartic(coefficients: NDArray[np.float64]) -> float:
    """The `x` that minimises the quartic `J` (§3): a real root of `J'` with `J'' > 0`.

    Of several minima the one of least `J` wins; ties (J even in x) go to the positive root.
    """
    A, B, C, D, E = coefficients
    roots = cubic_real_roots(4.0 * A, 3.0 * B, 2.0 * C, D)
    second = 12.0 * A * roots**2 + 6.0 * B * roots + 2.0 * C
    minima = roots[second > 0.0]
    if len(minima) == 0:
        raise ArithmeticError("the scale quartic has no minimum; the map has no extent")
    J = np.polyval(coefficients, minima)
    # J(0) = E bounds the scale of J; minima within round-off of the least are ties.
    best = np.flatnonzero(J.min() + 1e-12 * (abs(E) + abs(J.min())) >= J)
    return float(minima[best][np.argmax(minima[best])])


def scale_closed_form(a: NDArray[np.complex128], rho: NDArray[np.float64]) -> float:
    """With `b = 0` (the `p_1 = 0` anchor) `J` is a quadratic in `u = x²`: `u = Σαρ² / Σα²`."""
    alpha = np.abs(a) ** 2
    return math.sqrt(np.sum(alpha * rho**2) / np.sum(alpha**2))
