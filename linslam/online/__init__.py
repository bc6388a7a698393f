"""The online back-end: keyframes, constraints and GPS fixes arrive one at a time."""

from linslam.online.backend import (
    ONLINE_REFINE_CHOICES,
    GpsFix,
    OnlineBackEnd,
    OnlineStats,
    StreamResult,
    UpdateTimes,
    stream_graph,
    stream_order,
)

__all__ = [
    "ONLINE_REFINE_CHOICES",
    "GpsFix",
    "OnlineBackEnd",
    "OnlineStats",
    "StreamResult",
    "UpdateTimes",
    "stream_graph",
    "stream_order",
]
