"""The gait of a policy, from one episode's MCAP log: swing and extension of the four legs over a few seconds and
the footfall pattern (stance or swing per leg, estimated from the leg motion as robot.gait_analysis does, the
same on hardware and in the emulator).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from numpy.typing import NDArray

from minitaur_hil.plots.runs import FloatArray, RunDataError
from minitaur_hil.robot.gait_analysis import estimate_stance, leg_poses

__all__ = ["LegTrace", "gait_figure", "read_leg_trace"]

LEG_NAMES = ("front left", "back left", "front right", "back right")


@dataclass(frozen=True)
class LegTrace:
    """Measured leg poses of one episode: ``t`` (s from the episode start), swing and extension (T, 4) in rad."""

    path: Path
    t: FloatArray
    swing: FloatArray
    extension: FloatArray
    policy_hz: float


def read_leg_trace(path: Path) -> LegTrace:
    """The measured swing and extension of every leg at each policy step of the episode log at ``path``.

    :raises RunDataError: for a file that is not an episode log with motor readings.
    """
    from minitaur_hil.logs.reader import read_episode

    try:
        log = read_episode(path, topics=["/motors"])
    except (OSError, ValueError) as exc:
        raise RunDataError(f"{path}: not a readable episode log ({exc})") from None
    motors = [m for m in log.topic("/motors") if isinstance(m.get("q"), list) and len(m["q"]) == 8]
    if len(motors) < 2:
        raise RunDataError(f"{path}: fewer than two /motors messages, nothing to plot")
    policy_hz = 50.0
    if "config.toml" in log.attachments:
        try:
            config = tomllib.loads(log.attachments["config.toml"].decode())
            policy_hz = float(config.get("robot", {}).get("rates", {}).get("policy_hz", policy_hz))
        except (UnicodeDecodeError, tomllib.TOMLDecodeError, TypeError, ValueError):
            pass
    steps = np.array([float(m.get("step", i)) for i, m in enumerate(motors)])
    q = np.array([[np.nan if v is None else float(v) for v in m["q"]] for m in motors])
    swing, extension = leg_poses(q)
    return LegTrace(Path(path), (steps - steps[0]) / policy_hz, swing, extension, policy_hz)


def gait_figure(trace: LegTrace, start_s: float | None = None, seconds: float = 3.0) -> Figure:
    """Swing, extension and footfalls of the four legs over ``seconds`` from ``start_s`` (default: 1 s after the
    start, or the start of a shorter episode)."""
    if start_s is None:
        start_s = 1.0 if trace.t[-1] > 1.0 + seconds / 2 else 0.0
    window = (trace.t >= start_s) & (trace.t <= start_s + seconds)
    if window.sum() < 2:
        window = np.ones_like(trace.t, dtype=bool)
    t = trace.t[window]
    swing, extension = trace.swing[window], trace.extension[window]
    stance = estimate_stance(swing, extension)
    fig = Figure(figsize=(12, 8), layout="constrained")
    ax_swing, ax_ext, ax_feet = fig.subplots(3, 1, sharex=True, height_ratios=(2, 2, 1.2))
    for leg, name in enumerate(LEG_NAMES):
        ax_swing.plot(t, swing[:, leg], color=f"C{leg}", label=name)
        ax_ext.plot(t, extension[:, leg], color=f"C{leg}", label=name)
        starts, lengths = _runs(stance[:, leg])
        dt = 1.0 / trace.policy_hz
        ax_feet.broken_barh([(t[s], n * dt) for s, n in zip(starts, lengths, strict=True)], (leg - 0.4, 0.8),
                            color=f"C{leg}", label=name)  # fmt: skip
    ax_swing.set_title("Leg swing (positive: toe backward, under the body)", fontsize=10)
    ax_swing.set_ylabel("swing (rad)")
    ax_ext.set_title("Leg extension", fontsize=10)
    ax_ext.set_ylabel("extension (rad)")
    ax_feet.set_title("Footfalls: bars are stance (estimated from leg motion)", fontsize=10)
    ax_feet.set_yticks(range(4), LEG_NAMES)
    ax_feet.set_ylim(-0.6, 3.6)
    ax_feet.invert_yaxis()
    ax_feet.set_xlabel("time since the episode start (s)")
    for ax in (ax_swing, ax_ext, ax_feet):
        ax.grid(alpha=0.3)
    ax_swing.legend(fontsize=8, loc="upper right", ncols=4)
    fig.suptitle(f"Gait — {trace.path.name}", fontsize=11)
    return fig


def _runs(flags: NDArray[np.bool_]) -> tuple[list[int], list[int]]:
    """Start indices and lengths of the runs of True in ``flags``."""
    padded = np.concatenate([[False], np.asarray(flags, dtype=bool), [False]])
    change = np.flatnonzero(padded[1:] != padded[:-1])
    starts, ends = change[0::2], change[1::2]
    return [int(s) for s in starts], [int(e - s) for s, e in zip(starts, ends, strict=True)]
