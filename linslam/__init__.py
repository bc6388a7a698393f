"""linslam: a linear back-end for 2D pose-graph SLAM (the seed's method, DESIGN.md).

The library is numpy/scipy math and file formats; it prints nothing and imports nothing
of the simulator or the front-end.

    graph = read_g2o("intel.g2o")
    solution = solve(graph, refine="linear")      # the seed (§2-§6), then linear refinement
    write_g2o("intel-solved.g2o", graph, solution.poses)

The names below are loaded on first use (PEP 562), so that importing a light part of the
package (the CLI, `linslam.errors`) does not pay for numpy and scipy.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

#: Public name -> the module that defines it.
_EXPORTS = {
    "chi2": "linslam.cost",
    "edge_chi2": "linslam.cost",
    "edge_errors": "linslam.cost",
    "GraphError": "linslam.errors",
    "InputError": "linslam.errors",
    "LinslamError": "linslam.errors",
    "SolverError": "linslam.errors",
    "read_g2o": "linslam.formats",
    "read_tum": "linslam.formats",
    "write_g2o": "linslam.formats",
    "write_tum": "linslam.formats",
    "GeodeticOrigin": "linslam.gps",
    "GpsMeasurements": "linslam.gps",
    "GpsOptions": "linslam.gps",
    "EdgeKind": "linslam.graph",
    "PoseGraph": "linslam.graph",
    "OnlineBackEnd": "linslam.online",
    "stream_graph": "linslam.online",
    "OnlineOutlierFilter": "linslam.outliers",
    "OutlierOptions": "linslam.outliers",
    "detect_outliers": "linslam.outliers",
    "SE2": "linslam.se2",
    "wrap_angle": "linslam.se2",
    "REFINE_CHOICES": "linslam.solver",
    "Solution": "linslam.solver",
    "Stage": "linslam.solver",
    "solve": "linslam.solver",
}

__all__ = [
    "REFINE_CHOICES",
    "SE2",
    "EdgeKind",
    "GeodeticOrigin",
    "GpsMeasurements",
    "GpsOptions",
    "GraphError",
    "InputError",
    "LinslamError",
    "OnlineBackEnd",
    "OnlineOutlierFilter",
    "OutlierOptions",
    "PoseGraph",
    "Solution",
    "SolverError",
    "Stage",
    "chi2",
    "detect_outliers",
    "edge_chi2",
    "edge_errors",
    "read_g2o",
    "read_tum",
    "solve",
    "stream_graph",
    "wrap_angle",
    "write_g2o",
    "write_tum",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'linslam' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # loaded once
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})


if TYPE_CHECKING:
    from linslam.cost import chi2, edge_chi2, edge_errors
    from linslam.errors import GraphError, InputError, LinslamError, SolverError
    from linslam.formats import read_g2o, read_tum, write_g2o, write_tum
    from linslam.gps import GeodeticOrigin, GpsMeasurements, GpsOptions
    from linslam.graph import EdgeKind, PoseGraph
    from linslam.online import OnlineBackEnd, stream_graph
    from linslam.outliers import OnlineOutlierFilter, OutlierOptions, detect_outliers
    from linslam.se2 import SE2, wrap_angle
    from linslam.solver import REFINE_CHOICES, Solution, Stage, solve
