"""Scenario helpers: which way a push goes."""

from __future__ import annotations

import math
from typing import Literal

Direction = Literal["left", "right", "forward", "backward"]
_BODY_DIRECTIONS: dict[str, tuple[float, float]] = {
    "left": (0.0, 1.0),
    "right": (0.0, -1.0),
    "forward": (1.0, 0.0),
    "backward": (-1.0, 0.0),
}


def push_vector(
    direction: Direction | tuple[float, float, float], base_quat: tuple[float, float, float, float]
) -> tuple[float, float, float]:
    """A unit world vector: a named direction relative to the robot's heading (yaw of ``base_quat``, x y z w),
    or a given world vector normalised. Raises ValueError for an unknown name, a zero vector, or a component
    that is not a finite number (NaN would make the whole state NaN)."""
    if isinstance(direction, str):
        if direction not in _BODY_DIRECTIONS:
            raise ValueError(f"push direction must be one of {', '.join(_BODY_DIRECTIONS)}")
        bx, by = _BODY_DIRECTIONS[direction]
        qx, qy, qz, qw = base_quat
        yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
        c, s = math.cos(yaw), math.sin(yaw)
        return (c * bx - s * by, s * bx + c * by, 0.0)
    if not all(math.isfinite(v) for v in direction):
        raise ValueError(f"push direction vector must be finite, got {tuple(direction)}")
    biggest = max(abs(v) for v in direction)
    if biggest == 0.0:
        raise ValueError("push direction vector must not be zero")
    # Scaled by its largest component first, so that squaring neither overflows nor underflows.
    x, y, z = (v / biggest for v in direction)
    norm = math.sqrt(x * x + y * y + z * z)
    return (x / norm, y / norm, z / norm)
