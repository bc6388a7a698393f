"""Any recorded log the front-end reads, by its path: a log folder or a CARMEN log."""

from __future__ import annotations

from pathlib import Path

from frontends.carmen import is_carmen_path, read_carmen_log
from frontends.log_folder import read_log_folder
from frontends.sensor_log import SensorLog
from linslam.errors import InputError


def read_recorded_log(path: str | Path) -> SensorLog:
    """A log folder written by `linslam simulate`, or a CARMEN log (`.log`, `.log.gz`).

    Raises:
        InputError: no such path, an unknown kind of file, or an unreadable log.
    """
    path = Path(path)
    if path.is_dir():
        return read_log_folder(path)
    if not path.exists():
        raise InputError(
            "no such log: give a folder written by `linslam simulate` or a CARMEN .log/.log.gz",
            path,
        )
    if is_carmen_path(path):
        return read_carmen_log(path)
    raise InputError(
        "not a log this tool reads: give a folder written by `linslam simulate` or a CARMEN "
        ".log/.log.gz file",
        path,
    )
