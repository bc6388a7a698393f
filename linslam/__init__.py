"""linslam: a linear back-end for 2D pose-graph SLAM (the seed's method, DESIGN.md).

The library is numpy/scipy math and file formats; it prints nothing and imports nothing
of the simulator or the front-end.
"""

from linslam.cost import chi2, edge_chi2, edge_errors
from linslam.errors import GraphError, InputError, LinslamError, SolverError
from linslam.formats import read_g2o, read_tum, write_g2o, write_tum
from linslam.graph import EdgeKind, PoseGraph
from linslam.se2 import SE2, wrap_angle

__all__ = [
    "SE2",
    "EdgeKind",
    "GraphError",
    "InputError",
    "LinslamError",
    "PoseGraph",
    "SolverError",
    "chi2",
    "edge_chi2",
    "edge_errors",
    "read_g2o",
    "read_tum",
    "wrap_angle",
    "write_g2o",
    "write_tum",
]

from linslam.solver import REFINE_CHOICES, Solution, Stage, solve

__all__ += ["REFINE_CHOICES", "Solution", "Stage", "solve"]
