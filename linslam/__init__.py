"""linslam: a linear back-end for 2D pose-graph SLAM (the seed's method, DESIGN.md).

The library is numpy/scipy math and file formats; it prints nothing and imports nothing
of the simulator or the front-end.

    graph = read_g2o("intel.g2o")
    solution = solve(graph, refine="linear")      # the seed (§2-§6), then linear refinement
    write_g2o("intel-solved.g2o", graph, solution.poses)
"""

from linslam.cost import chi2, edge_chi2, edge_errors
from linslam.errors import GraphError, InputError, LinslamError, SolverError
from linslam.formats import read_g2o, read_tum, write_g2o, write_tum
from linslam.gps import GeodeticOrigin, GpsMeasurements, GpsOptions
from linslam.graph import EdgeKind, PoseGraph
from linslam.online import OnlineBackEnd, stream_graph
from linslam.outliers import OnlineOutlierFilter, OutlierOptions, detect_outliers
from linslam.se2 import SE2, wrap_angle
from linslam.solver import REFINE_CHOICES, Solution, Stage, solve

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
