"""Motive's Y-up world to the robot's Z-up world and back (docs/reference/natnet.md §9).

The change of basis is C = +90° about X: p_z = C p_y = (x, −z, y). Orientations are re-expressed in the
new basis on both sides, R_z = C R_y Cᵀ, so a body defined in Motive with its axes along the Y-up world
axes reads as the identity in the Z-up world too. For a quaternion, that conjugation by a rotation about
X just rotates the vector part: (qx, qy, qz, qw) -> (qx, −qz, qy, qw).
"""

from __future__ import annotations

from minitaur_hil.mocap.sample import Quat, Vec3


def position_yup_to_zup(x: float, y: float, z: float) -> Vec3:
    return (x, -z, y)


def quat_yup_to_zup(qx: float, qy: float, qz: float, qw: float) -> Quat:
    return (qx, -qz, qy, qw)


def position_zup_to_yup(x: float, y: float, z: float) -> Vec3:
    return (x, z, -y)


def quat_zup_to_yup(qx: float, qy: float, qz: float, qw: float) -> Quat:
    return (qx, qz, -qy, qw)
