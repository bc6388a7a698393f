"""The ablation grid: its cells, their seeds, their folder names, and the option parsers.

A cell's seed depends on its seed index only (spawned from one `SeedSequence`), never on
the switches, so every configuration of one seed index sees the same simulated run.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sim.errors import SimError


class AblationError(SimError):
    """A sweep that cannot run as asked: bad grid values, a foreign or locked output folder."""


@dataclass(frozen=True)
class Cell:
    """One experiment of the grid: what `run_experiment` needs, plus its place in the grid.

    Attributes:
        world: path of the world YAML file (absolute, so that any worker can read it).
        world_name: the world's name in folder names and results (the file's stem).
        route: the route's name in the world file.
        seed_index: index of the seed in the sweep (0 .. seeds-1).
        seed: the seed of the whole experiment, spawned from the sweep's base seed.
    """

    world: str
    world_name: str
    route: str
    seed_index: int
    seed: int
    gps: bool
    outliers: bool
    false_loops: float
    refine: str = "linear"
    baselines: bool = True

    @property
    def name(self) -> str:
        """The cell's folder name: stable, readable, unique within a sweep."""
        return ".".join(
            [
                _safe_name(self.world_name),
                _safe_name(self.route),
                f"seed-{self.seed_index}",
                f"gps-{on_off(self.gps)}",
                f"outliers-{on_off(self.outliers)}",
                f"false-loops-{format_fraction(self.false_loops)}",
                # the default stage adds nothing: folders of sweeps without the axis stay valid
                *([] if self.refine == "linear" else [f"refine-{self.refine}"]),
            ]
        )

    def parameters(self) -> dict[str, Any]:
        """Everything the cell's result depends on (compared when a sweep resumes)."""
        return {
            "world_name": self.world_name,
            "route": self.route,
            "seed_index": self.seed_index,
            "seed": self.seed,
            "gps": self.gps,
            "outliers": self.outliers,
            "false_loops": self.false_loops,
            "refine": self.refine,
            "baselines": self.baselines,
        }


@dataclass(frozen=True)
class AblationGrid:
    """What to sweep. Validated on construction (`AblationError` names the bad value).

    Attributes:
        worlds: world YAML paths.
        seeds: number of seed indices per configuration (>= 1).
        routes: route names (see the module docstring), or None for each world's default.
        gps, outliers: the switch values to sweep.
        false_loops: fractions of verified loop closures turned false on purpose, in [0, 1].
        base_seed: seed of the `SeedSequence` that every cell's seed is spawned from.
        refine: the linslam stages to sweep ("none", "linear", "gauss-newton"): the online
            estimate's refine, which also steers the loop-closure search.
        baselines: passed to every experiment unchanged.
    """

    worlds: tuple[str, ...]
    seeds: int
    routes: tuple[str, ...] | None = None
    gps: tuple[bool, ...] = (True,)
    outliers: tuple[bool, ...] = (True,)
    false_loops: tuple[float, ...] = (0.0,)
    base_seed: int = 0
    refine: tuple[str, ...] = ("linear",)
    baselines: bool = True

    def __post_init__(self) -> None:
        from linslam.solver import REFINE_CHOICES

        if isinstance(self.refine, str):  # one stage, as the single-valued option once was
            object.__setattr__(self, "refine", (self.refine,))
        for stage in self.refine:
            if stage not in REFINE_CHOICES:
                raise AblationError(
                    f"--refine: {stage!r} is not one of {', '.join(REFINE_CHOICES)} "
                    "(example: --refine none,linear,gauss-newton)"
                )
        if not self.worlds:
            raise AblationError("give at least one world file")
        if not (isinstance(self.seeds, int) and self.seeds >= 1):
            raise AblationError(f"--seeds must be a whole number >= 1, not {self.seeds!r}")
        if not (isinstance(self.base_seed, int) and self.base_seed >= 0):
            raise AblationError(f"--base-seed must be a whole number >= 0, not {self.base_seed!r}")
        for option, values in (
            ("--routes", self.routes),
            ("--gps", self.gps),
            ("--outliers", self.outliers),
            ("--false-loops", self.false_loops),
            ("--refine", self.refine),
            ("WORLD", self.worlds),
        ):
            if values is None:
                continue
            if len(values) == 0:
                raise AblationError(f"{option}: give at least one value")
            if len(set(values)) != len(values):
                raise AblationError(f"{option}: a value is listed twice in {list(values)}")
        for fraction in self.false_loops:
            if not (math.isfinite(fraction) and 0.0 <= fraction <= 1.0):
                raise AblationError(
                    f"--false-loops: {fraction!r} is not a fraction of loop closures in [0, 1]"
                )

    def cell_seeds(self) -> list[int]:
        """The experiment seed of each seed index: spawned from one `SeedSequence`."""
        children = np.random.SeedSequence(self.base_seed).spawn(self.seeds)
        return [int(child.generate_state(1, np.uint32)[0]) for child in children]

    def cells(self) -> list[Cell]:
        """Every cell, in grid order (world, route, seed, gps, outliers, false_loops, refine).

        Raises:
            AblationError: an unreadable world, unknown routes, two worlds of one name.
            ConfigError: a world file that is not valid.
        """
        from sim.world.config import load_world

        worlds = []
        for path in self.worlds:
            if not Path(path).is_file():
                raise AblationError(f"{path}: no such world file")
            worlds.append((str(Path(path).resolve()), load_world(path)))
        names = [_safe_name(w.name) for _, w in worlds]
        for name in names:
            if names.count(name) > 1:
                raise AblationError(
                    f"two worlds are named {name!r} (file stems); rename one of the files"
                )
        if self.routes is not None:
            known = {route for _, w in worlds for route in w.routes}
            unknown = [route for route in self.routes if route not in known]
            if unknown:
                raise AblationError(
                    f"--routes: no world defines {', '.join(unknown)} "
                    f"(routes: {', '.join(sorted(known))})"
                )
        seeds = self.cell_seeds()
        cells = []
        for path, world in worlds:
            if self.routes is None:
                routes = [world.default_route]
            else:
                routes = [route for route in self.routes if route in world.routes]
                if not routes:
                    raise AblationError(
                        f"{path}: defines none of --routes {', '.join(self.routes)} "
                        f"(it has {', '.join(world.routes)})"
                    )
            # Without a receiver the GPS switch changes nothing: sweep it only where it can.
            gps_values = self.gps if world.gps.enabled else (False,)
            for route in routes:
                for seed_index, seed in enumerate(seeds):
                    for gps in gps_values:
                        for outliers in self.outliers:
                            for fraction in self.false_loops:
                                cells.extend(
                                    Cell(
                                        world=path,
                                        world_name=world.name,
                                        route=route,
                                        seed_index=seed_index,
                                        seed=seed,
                                        gps=gps,
                                        outliers=outliers,
                                        false_loops=float(fraction),
                                        refine=stage,
                                        baselines=self.baselines,
                                    )
                                    for stage in self.refine
                                )
        cell_names = [cell.name for cell in cells]
        if len(set(cell_names)) != len(cell_names):
            raise AblationError("two cells would share a folder name; rename a world or route")
        return cells


def format_fraction(value: float) -> str:
    """`0.1 -> "0.1"`, `0.0 -> "0"`: the shortest text that reads back as the same float."""
    return np.format_float_positional(value, trim="-")


def parse_switches(text: str, option: str) -> tuple[bool, ...]:
    """`"on,off" -> (True, False)`; anything but on/off is an `AblationError`."""
    values = []
    for item in _split_list(text, option):
        if item.lower() not in ("on", "off"):
            raise AblationError(f"{option}: {item!r} is not on or off (example: {option} on,off)")
        values.append(item.lower() == "on")
    return tuple(values)


def parse_fractions(text: str, option: str) -> tuple[float, ...]:
    """`"0,0.1" -> (0.0, 0.1)`; each must be a number (range checked by the grid)."""
    values = []
    for item in _split_list(text, option):
        try:
            values.append(float(item))
        except ValueError:
            raise AblationError(
                f"{option}: {item!r} is not a number (example: {option} 0,0.1)"
            ) from None
    return tuple(values)


def parse_names(text: str, option: str) -> tuple[str, ...]:
    """`"loop,tour" -> ("loop", "tour")`."""
    return tuple(_split_list(text, option))


def _split_list(text: str, option: str) -> list[str]:
    items = [item.strip() for item in text.split(",")]
    if not text.strip() or any(not item for item in items):
        raise AblationError(f"{option}: expected a comma-separated list, got {text!r}")
    return items


def on_off(value: bool) -> str:
    return "on" if value else "off"


def _safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_-]+", "-", name).strip("-") or "unnamed"


def cell_dir(out_dir: Path, cell: Cell) -> Path:
    """The folder of a cell's results."""
    return Path(out_dir) / "cells" / cell.name
