"""Terrains for the emulated world: flat ground, a slope, scattered wooden blocks, steps down.

A terrain is named by a short spec string (the CLI's ``--terrain``):

=================  ===================================================================================
``flat``           the pybullet plane
``slope:DEG``      flat for 0.5 m ahead of the robot, then a ramp rising at DEG degrees (default 10) for
                   2 m, then a plateau; negative DEG gives a ramp down from a raised start platform
``blocks:N``       N (default 30) wooden blocks, 1–4 cm high, 8–25 cm wide, scattered 0.4–4 m ahead
``steps:H``        the robot starts on a platform; 4 steps down of H metres each (default 0.03), 0.4 m deep
=================  ===================================================================================

Everything is built from boxes on top of the plane (no heightfield: box contacts are cheaper and exact).
Block placement draws from the world's seeded generator, so a seed fixes the terrain.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pybullet as pb

TerrainKind = Literal["flat", "slope", "blocks", "steps"]
_DEFAULTS: dict[str, float] = {"flat": 0.0, "slope": 10.0, "blocks": 30.0, "steps": 0.03}
_WOOD_RGBA = [0.72, 0.52, 0.30, 1.0]
_GROUND_RGBA = [0.55, 0.55, 0.58, 1.0]


@dataclass(frozen=True)
class TerrainSpec:
    """A parsed terrain spec: a kind and its one numeric parameter."""

    kind: TerrainKind = "flat"
    value: float = 0.0

    @classmethod
    def parse(cls, spec: str) -> TerrainSpec:
        """Parse ``kind[:value]``; raises ValueError naming the allowed kinds."""
        name, _, arg = spec.strip().partition(":")
        name = name.lower()
        if name not in _DEFAULTS:
            raise ValueError(f"unknown terrain {spec!r}; allowed: flat, slope:DEG, blocks:N, steps:H")
        try:
            value = float(arg) if arg else _DEFAULTS[name]
        except ValueError as exc:
            raise ValueError(f"terrain {spec!r}: parameter {arg!r} is not a number") from exc
        if name == "slope" and not -30.0 <= value <= 30.0:
            raise ValueError(f"terrain {spec!r}: slope must be within ±30 degrees")
        if name == "blocks" and not 0 <= value <= 500:
            raise ValueError(f"terrain {spec!r}: block count must be 0..500")
        if name == "steps" and not 0.0 < value <= 0.15:
            raise ValueError(f"terrain {spec!r}: step height must be in (0, 0.15] m")
        return cls(kind=name, value=value)  # type: ignore[arg-type]

    def __str__(self) -> str:
        return self.kind if self.kind == "flat" else f"{self.kind}:{self.value:g}"


def _box(
    client: int,
    half: tuple[float, float, float],
    pos: tuple[float, float, float],
    orn: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0),
    friction: float = 1.0,
    rgba: list[float] | None = None,
) -> int:
    col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=client)
    vis = pb.createVisualShape(
        pb.GEOM_BOX, halfExtents=half, rgbaColor=rgba or _WOOD_RGBA, physicsClientId=client
    )
    body = pb.createMultiBody(0.0, col, vis, basePosition=pos, baseOrientation=orn, physicsClientId=client)
    pb.changeDynamics(body, -1, lateralFriction=friction, physicsClientId=client)
    return int(body)


def build_terrain(client: int, spec: TerrainSpec, rng: np.random.Generator, friction: float = 1.0) -> float:
    """Add the terrain's bodies (the plane is already loaded); return the ground height under the spawn point."""
    if spec.kind == "slope":
        return _build_slope(client, spec.value, friction)
    if spec.kind == "blocks":
        _build_blocks(client, int(spec.value), rng, friction)
        return 0.0
    if spec.kind == "steps":
        return _build_steps(client, spec.value, friction)
    return 0.0


def _build_slope(client: int, degrees: float, friction: float) -> float:
    start, length, thick = 0.5, 2.0, 0.05
    angle = math.radians(abs(degrees))
    rise = length * math.sin(angle)
    platform = 0.0 if degrees >= 0 else rise
    # A thin box pitched by the slope angle; its top surface passes through (start, platform) at the low or
    # high end. Pitch about +y lowers +x, so a rising ramp needs a negative pitch.
    pitch = -angle if degrees >= 0 else angle
    orn = pb.getQuaternionFromEuler([0.0, pitch, 0.0])
    half_len = length / 2.0
    cx = start + half_len * math.cos(angle) + thick * math.sin(angle) * (1 if degrees >= 0 else -1)
    top_mid = rise / 2.0
    cz = top_mid - thick * math.cos(angle)
    _box(client, (half_len, 1.5, thick), (cx, 0.0, cz), tuple(orn), friction, _GROUND_RGBA)  # type: ignore[arg-type]
    end_x = start + length * math.cos(angle)
    high = rise if degrees >= 0 else 0.0
    if high > 0.0:
        _box(
            client,
            (1.5, 1.5, high / 2.0),
            (end_x + 1.5, 0.0, high / 2.0),
            friction=friction,
            rgba=_GROUND_RGBA,
        )
    if platform > 0.0:
        _box(
            client,
            (1.0, 1.5, platform / 2.0),
            (start - 1.0, 0.0, platform / 2.0),
            friction=friction,
            rgba=_GROUND_RGBA,
        )
    return platform


def _build_blocks(client: int, count: int, rng: np.random.Generator, friction: float) -> None:
    for _ in range(count):
        hx, hy = rng.uniform(0.04, 0.125, size=2)
        hz = rng.uniform(0.005, 0.02)
        x = rng.uniform(0.4, 4.0)
        y = rng.uniform(-1.0, 1.0)
        yaw = rng.uniform(-math.pi, math.pi)
        orn = pb.getQuaternionFromEuler([0.0, 0.0, yaw])
        _box(
            client,
            (float(hx), float(hy), float(hz)),
            (float(x), float(y), float(hz)),
            tuple(orn),  # type: ignore[arg-type]
            friction,
        )


def _build_steps(client: int, height: float, friction: float) -> float:
    n_steps, depth = 4, 0.4
    top = n_steps * height
    # Start platform (under the robot) reaches 0.4 m ahead; each next step is one height lower.
    _box(client, (1.0, 1.5, top / 2.0), (-0.6, 0.0, top / 2.0), friction=friction)
    for k in range(1, n_steps):
        h = top - k * height
        _box(client, (depth / 2.0, 1.5, h / 2.0), (0.4 + (k - 0.5) * depth, 0.0, h / 2.0), friction=friction)
    return top
