"""The front-end: KISS-ICP odometry, keyframes and scan-matched loop closures for a 2D lidar.

    frontend = FrontEnd(FrontEndConfig(), backend)      # backend: any `BackEnd`
    for scan in scans:
        frontend.process_scan(scan.t_s, scan.ranges_m, scan.angles_rad, wheel_pose)

Offline: `frontends.offline.process_log` / `linslam frontend LOGDIR --out DIR`.
"""

from frontends.config import FrontEndConfig, load_frontend_config
from frontends.false_loops import LoopClosure
from frontends.keyframes import Keyframe
from frontends.loop_closure import LoopVerdict
from frontends.pipeline import BackEnd, FrontEnd, OdometryOnlyBackEnd, ScanResult

__all__ = [
    "BackEnd",
    "FrontEnd",
    "FrontEndConfig",
    "Keyframe",
    "LoopClosure",
    "LoopVerdict",
    "OdometryOnlyBackEnd",
    "ScanResult",
    "load_frontend_config",
]
