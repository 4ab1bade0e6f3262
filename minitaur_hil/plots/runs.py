"""A training run's numbers as arrays, for the figures: ``metrics.csv`` (one row per episode), ``updates.csv`` (one
row per gradient step, reduced to block means) and, when ``evaluate --checkpoints --json`` wrote one,
``evaluation.json`` (the deterministic upright speed of each policy snapshot)."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = ["RunSeries", "binned", "load_run"]

FloatArray = NDArray[np.float64]

EPISODE_FLOATS = (
    "episode", "total_steps", "return", "speed_m_s", "terminated", "alpha", "entropy", "steps", "updates",
)  # fmt: skip
UPDATE_FLOATS = (
    "update", "critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "target_entropy", "q1", "q_pi",
    "target_q",
)  # fmt: skip
#: updates.csv holds one row per gradient step (160k in the paper's run): the figures take block means.
MAX_UPDATE_POINTS = 2000


class RunDataError(ValueError):
    """A run folder whose files cannot be read; the message names the file."""


@dataclass
class RunSeries:
    name: str
    root: Path
    episodes: dict[str, FloatArray] = field(default_factory=dict)
    end_reasons: list[str] = field(default_factory=list)
    updates: dict[str, FloatArray] = field(default_factory=dict)
    evaluation: list[tuple[int, float]] = field(default_factory=list)  # (training steps, upright speed m/s)

    @property
    def steps(self) -> FloatArray:
        return self.episodes.get("total_steps", np.zeros(0))

    @property
    def episode_numbers(self) -> FloatArray:
        return self.episodes.get("episode", np.zeros(0))


def _float(text: str | None) -> float:
    try:
        return float(text) if text not in (None, "") else math.nan
    except ValueError:
        return math.nan


def _read_rows(path: Path) -> list[dict[str, str]]:
    from minitaur_hil.system.metrics import read_csv

    try:
        return read_csv(path)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise RunDataError(f"{path}: cannot be read ({exc})") from None


def _block_means(columns: dict[str, list[float]], max_points: int) -> dict[str, FloatArray]:
    n = len(next(iter(columns.values()), []))
    block = max(1, math.ceil(n / max_points))
    out: dict[str, FloatArray] = {}
    for name, values in columns.items():
        arr = np.asarray(values, dtype=np.float64)
        usable = (len(arr) // block) * block
        if usable == 0:
            out[name] = arr
            continue
        out[name] = np.nanmean(arr[:usable].reshape(-1, block), axis=1) if block > 1 else arr
    return out


def load_run(root: Path, name: str | None = None) -> RunSeries:
    """Read one run folder. A run without ``metrics.csv`` is an error; the other files are optional.

    :raises RunDataError: naming the file that is missing or unreadable.
    """
    root = Path(root)
    metrics = root / "metrics.csv"
    if not metrics.is_file():
        raise RunDataError(f"{root} is not a training run: no metrics.csv (has it finished an episode?)")
    rows = _read_rows(metrics)
    series = RunSeries(name=name or root.name, root=root)
    series.episodes = {c: np.array([_float(r.get(c)) for r in rows]) for c in EPISODE_FLOATS}
    series.end_reasons = [r.get("end_reason") or "?" for r in rows]
    updates = root / "updates.csv"
    if updates.is_file():
        urows = _read_rows(updates)
        if urows:
            series.updates = _block_means(
                {c: [_float(r.get(c)) for r in urows] for c in UPDATE_FLOATS}, MAX_UPDATE_POINTS
            )
            # An update ran after the first episode whose row counts it: it is placed at that row's steps.
            done = np.nan_to_num(series.episodes["updates"], nan=0.0)
            row = np.searchsorted(done, series.updates["update"], side="left")
            steps = series.episodes["total_steps"]
            placed = steps[np.minimum(row, len(steps) - 1)] if len(steps) else np.zeros(len(row))
            series.updates["total_steps"] = np.asarray(placed, dtype=np.float64)
    evaluation = root / "evaluation.json"
    if evaluation.is_file():
        try:
            reports = json.loads(evaluation.read_text(encoding="utf-8"))
            points = {
                int(r["env_steps"]): float(r["mean"]["upright_speed_m_s"]) for r in reports if r["env_steps"]
            }
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise RunDataError(f"{evaluation}: not an `evaluate --json` report ({exc})") from None
        series.evaluation = sorted(points.items())
    return series


def binned(x: FloatArray, y: FloatArray, edges: FloatArray) -> FloatArray:
    """Mean of ``y`` over the points whose ``x`` falls in each bin [edges[i], edges[i+1]); NaN for an empty bin."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    out = np.full(len(edges) - 1, np.nan)
    index = np.digitize(x, edges) - 1
    for i in range(len(out)):
        chosen = y[(index == i) & np.isfinite(y)]
        if chosen.size:
            out[i] = float(chosen.mean())
    return out
