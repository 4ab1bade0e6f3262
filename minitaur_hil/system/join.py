"""Join mocap poses to control steps by timestamp.

A step's base position is interpolated linearly between the two tracked mocap samples that bracket the
step's time, and only when those samples are close enough in time (``max_gap_s``). A step with no such pair
has no fresh tracked pose: it is flagged, and any transition touching it gets no reward. Nothing is
extrapolated: a guessed pose would be a guessed reward.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from minitaur_hil.system.episode import MocapTrack


@dataclass(frozen=True)
class JoinedPoses:
    pos: npt.NDArray[np.float64]  # (N, 3), NaN where not fresh
    fresh: npt.NDArray[np.bool_]  # (N,)

    @property
    def n_stale(self) -> int:
        return int((~self.fresh).sum())


def interpolate_poses(step_t: npt.NDArray[np.float64], track: MocapTrack, max_gap_s: float) -> JoinedPoses:
    """Base positions at ``step_t`` from the tracked samples of ``track``.

    :param step_t: step times on the common clock, seconds, any order.
    :param track: mocap samples; untracked or non-finite samples are ignored.
    :param max_gap_s: the longest interval between the two bracketing samples that still counts as fresh.
    """
    n = len(step_t)
    pos = np.full((n, 3), np.nan)
    fresh = np.zeros(n, dtype=bool)
    ok = track.tracked & np.isfinite(track.t) & np.all(np.isfinite(track.pos), axis=1)
    t = track.t[ok]
    p = track.pos[ok]
    if len(t) == 0 or n == 0:
        return JoinedPoses(pos, fresh)
    order = np.argsort(t, kind="stable")
    t = t[order]
    p = p[order]
    # hi = index of the first sample at or after the step; lo = hi - 1 (or hi itself on an exact hit)
    hi = np.searchsorted(t, step_t, side="left")
    exact = (hi < len(t)) & (t[np.minimum(hi, len(t) - 1)] == step_t)
    lo = np.where(exact, hi, hi - 1)
    inside = (lo >= 0) & (hi < len(t))
    lo_c = np.clip(lo, 0, len(t) - 1)
    hi_c = np.clip(hi, 0, len(t) - 1)
    gap = t[hi_c] - t[lo_c]
    fresh = inside & (gap <= max_gap_s)
    span = np.where(gap > 0, gap, 1.0)
    w = np.where(gap > 0, (step_t - t[lo_c]) / span, 0.0)
    interp = p[lo_c] + w[:, None] * (p[hi_c] - p[lo_c])
    pos = np.where(fresh[:, None], interp, np.nan)
    return JoinedPoses(pos, fresh)
