"""The online back-end: keyframes, constraints and GPS fixes arrive one at a time.

backend.py    OnlineBackEnd: the stages below, wired; the one estimate after each arrival
arrivals.py   the keyframes and constraints as they arrived (buffers every stage reads)
seed.py       the seed's Processes 1 and 2 on arrival: coincident sets, similarity rows
linear.py     the incremental linear estimate: headings, positions, the lag bound
growing.py    GrowingLaplacian: a factor grown by pendant chains and low-rank terms
gps.py        the estimate with GPS fixes, incrementally (warm-started PCG)
pcg.py        preconditioned conjugate gradients (one loop for every stage)
gated.py      GatedBackEnd: the §5 outlier filter deciding what enters OnlineBackEnd
auxiliary.py  AuxiliaryOnlineBackEnd: OnlineBackEnd on the auxiliary-pose odometry model
stream.py     streaming a whole graph keyframe by keyframe, StreamResult
"""

from linslam.online.auxiliary import AuxiliaryOnlineBackEnd
from linslam.online.backend import ONLINE_REFINE_CHOICES, GpsFix, OnlineBackEnd
from linslam.online.gated import BackEndTimings, Closure, GatedBackEnd
from linslam.online.linear import OnlineStats
from linslam.online.stream import StreamResult, stream_graph, stream_order

__all__ = [
    "ONLINE_REFINE_CHOICES",
    "AuxiliaryOnlineBackEnd",
    "BackEndTimings",
    "Closure",
    "GatedBackEnd",
    "GpsFix",
    "OnlineBackEnd",
    "OnlineStats",
    "StreamResult",
    "stream_graph",
    "stream_order",
]
