"""The whole robot for Foxglove's 3D panel: a ``foxglove.SceneUpdate`` of the chassis and the four legs.

Built from what every step measures (the base pose and the eight motor angles) through the legs' forward
kinematics (:mod:`minitaur_hil.robot.kinematics`), so the robot and the emulator draw the same way, live and in
the episode logs (``/robot_scene``). The chassis is a box at the base pose, each leg a line strip hip → knee →
toe → knee → hip (its five-bar linkage) and each toe a sphere. A leg whose angles are unknown is left out.
"""

from __future__ import annotations

from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from minitaur_hil.logs.channels import BASE_FRAME
from minitaur_hil.robot.kinematics import leg_points

__all__ = ["ENTITY_ID", "base_transform", "robot_scene"]

ENTITY_ID: Final = "minitaur"
_CHASSIS_SIZE: Final = {"x": 0.46, "y": 0.16, "z": 0.05}  # m, the box between the side plates
_ZERO_TIME: Final = {"sec": 0, "nsec": 0}  # a lifetime of 0: until the next update replaces it
_CHASSIS_COLOUR: Final = {"r": 0.35, "g": 0.38, "b": 0.42, "a": 0.9}
_LEFT_COLOUR: Final = {"r": 0.12, "g": 0.47, "b": 0.71, "a": 1.0}
_RIGHT_COLOUR: Final = {"r": 0.84, "g": 0.37, "b": 0.0, "a": 1.0}
_IDENTITY: Final = {
    "position": {"x": 0.0, "y": 0.0, "z": 0.0},
    "orientation": {"x": 0, "y": 0, "z": 0, "w": 1},
}


def _point(p: NDArray[np.float64]) -> dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def base_transform(pos: NDArray[np.float64], quat: NDArray[np.float64]) -> dict[str, Any]:
    """The FrameTransforms message world → base for a base pose (the encoder fills the timestamp)."""
    x, y, z = (float(v) for v in pos)
    qx, qy, qz, qw = (float(v) for v in quat)
    transform = {
        "parent_frame_id": "world",
        "child_frame_id": BASE_FRAME,
        "translation": {"x": x, "y": y, "z": z},
        "rotation": {"x": qx, "y": qy, "z": qz, "w": qw},
    }
    return {"transforms": [transform]}


def robot_scene(
    pos: NDArray[np.float64], quat: NDArray[np.float64], motor_q: NDArray[np.float64]
) -> dict[str, Any]:
    """The SceneUpdate message (without its entity's timestamp, which the log's encoder fills from the log
    time) for a base pose (world, Z up; quaternion x, y, z, w) and the motor angles (rad)."""
    points = leg_points(pos, quat, motor_q)
    lines: list[dict[str, Any]] = []
    spheres: list[dict[str, Any]] = []
    for leg in range(4):
        hips, knees, toe = points.hips[leg], points.knees[leg], points.toes[leg]
        if not (np.all(np.isfinite(knees)) and np.all(np.isfinite(toe))):
            continue
        colour = _LEFT_COLOUR if leg < 2 else _RIGHT_COLOUR
        strip = [hips[0], knees[0], toe, knees[1], hips[1]]
        lines.append(
            {
                "type": 0,  # LINE_STRIP
                "pose": _IDENTITY,
                "thickness": 0.012,
                "scale_invariant": False,
                "points": [_point(p) for p in strip],
                "color": colour,
                "colors": [],
                "indices": [],
            }
        )
        spheres.append(
            {
                "pose": {"position": _point(toe), "orientation": _IDENTITY["orientation"]},
                "size": {"x": 0.03, "y": 0.03, "z": 0.03},
                "color": colour,
            }
        )
    x, y, z = (float(v) for v in pos)
    qx, qy, qz, qw = (float(v) for v in quat)
    chassis = {
        "pose": {"position": {"x": x, "y": y, "z": z}, "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}},
        "size": _CHASSIS_SIZE,
        "color": _CHASSIS_COLOUR,
    }
    entity = {
        "frame_id": "world",
        "id": ENTITY_ID,
        "lifetime": _ZERO_TIME,
        "frame_locked": False,
        "metadata": [],
        "arrows": [],
        "cubes": [chassis],
        "spheres": spheres,
        "cylinders": [],
        "lines": lines,
        "triangles": [],
        "texts": [],
        "models": [],
    }
    return {"deletions": [], "entities": [entity]}
