"""False loop closures injected on purpose, to exercise the outlier module (§5).

For each verified closure, with probability `fraction`, one false closure is made:
"corrupt" replaces the verified transform by a wrong one (offset by `min_error_m` to
`max_error_m` in a random direction and turned by up to 30°); "add" keeps the verified
closure and adds one between the new keyframe and an earlier keyframe that is far from it
(a place that does not match), claiming the two nearly coincide, as an aliased scan match
would; "mixed" picks one of the two at random. Every injected closure is labelled, so the
evaluation can score the outlier module. Seeded: same seed, same closures.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from frontends.config import FalseLoopConfig
from linslam.se2 import SE2

Injected = Literal["corrupt", "add"]


@dataclass(frozen=True)
class LoopClosure:
    """A constraint `T_ik` (pose of keyframe `k` in keyframe `i`'s frame) sent to the back-end.

    `injected`: None for a verified closure, else how it was made false on purpose.
    `candidate`: the index of the verification it came from in the front-end's candidate log.
    """

    i: int
    k: int
    T_ik: SE2
    covariance: NDArray[np.float64]
    injected: Injected | None = None
    candidate: int | None = None


class FalseLoopInjector:
    """Turns a stream of verified closures into one with labelled false closures mixed in."""

    def __init__(self, config: FalseLoopConfig):
        self.config = config
        self._rng = np.random.default_rng(config.seed)

    def _wrong_offset(self) -> SE2:
        c = self.config
        r = self._rng.uniform(c.min_error_m, c.max_error_m)
        phi = self._rng.uniform(-math.pi, math.pi)
        turn = self._rng.uniform(-math.radians(30.0), math.radians(30.0))
        return SE2.from_xy_theta(r * math.cos(phi), r * math.sin(phi), turn)

    def inject(self, closure: LoopClosure, estimate: NDArray[np.float64]) -> list[LoopClosure]:
        """The closures to send in place of a verified `closure`, given the `(N, 3)` estimate."""
        c = self.config
        if c.fraction <= 0.0 or self._rng.uniform() >= c.fraction:
            return [closure]
        mode = c.mode
        if mode == "mixed":
            mode = "corrupt" if self._rng.uniform() < 0.5 else "add"
        if mode == "add":
            distance = np.hypot(*(estimate[: closure.k, :2] - estimate[closure.k, :2]).T)
            far = np.flatnonzero(distance > c.min_error_m)
            if len(far):
                j = int(self._rng.choice(far))
                # the aliased match a fooled scan matcher would report: "these two nearly coincide"
                small = SE2.from_xy_theta(*self._rng.normal(0.0, [0.2, 0.2, 0.05]))
                false = LoopClosure(
                    j, closure.k, small, closure.covariance, "add", closure.candidate
                )
                return [closure, false]
            mode = "corrupt"  # nowhere far enough yet: fall back to a wrong transform
        wrong = closure.T_ik @ self._wrong_offset()
        return [
            LoopClosure(
                closure.i, closure.k, wrong, closure.covariance, "corrupt", closure.candidate
            )
        ]
