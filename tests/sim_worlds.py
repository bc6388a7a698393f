"""Small in-code worlds for the simulator's tests (built like world files, validated alike)."""

from __future__ import annotations

from typing import Any

from sim.world.config import WorldConfig, world_from_dict

ROOM_X_M, ROOM_Y_M, WALL_M = 10.0, 6.0, 0.2


def box_room_walls() -> list[dict[str, Any]]:
    """Four walls whose inner faces are x = 0, x = 10, y = 0, y = 6."""
    h = WALL_M / 2
    return [
        {"start": [-h, -h], "end": [ROOM_X_M + h, -h], "thickness_m": WALL_M},
        {"start": [ROOM_X_M + h, -h], "end": [ROOM_X_M + h, ROOM_Y_M + h], "thickness_m": WALL_M},
        {"start": [ROOM_X_M + h, ROOM_Y_M + h], "end": [-h, ROOM_Y_M + h], "thickness_m": WALL_M},
        {"start": [-h, ROOM_Y_M + h], "end": [-h, -h], "thickness_m": WALL_M},
    ]


def box_room(**sections: Any) -> WorldConfig:
    """The 10 x 6 m box room with one short route; keyword sections override the defaults."""
    data: dict[str, Any] = {
        "gps_origin": {"lat_deg": 47.0, "lon_deg": 8.0, "alt_m": 400.0},
        "geometry": {"walls": box_room_walls()},
        "routes": {
            "short": {
                "start": [2.0, 2.0],
                "segments": [
                    {"type": "goto", "to": [7.0, 2.0]},
                    {"type": "rotate", "angle_deg": 180},
                    {"type": "goto", "to": [7.0, 4.0]},
                    {"type": "goto", "to": [2.0, 4.0]},
                ],
            }
        },
    }
    data.update(sections)
    return world_from_dict(data, "<box room>", "box_room")
