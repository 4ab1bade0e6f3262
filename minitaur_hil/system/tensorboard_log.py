"""TensorBoard event files beside ``metrics.csv``: ``RUN/tensorboard/``, when the ``tensorboard`` package is there.

The CSV files stay the record (``plot`` reads them, a crash cannot lose a row of them); the event files are a
second view for people who already watch their other runs in TensorBoard. So nothing here may stop a run: a
missing package is one info line, and a write that fails (a full disk) is logged once and turns the view off.

Episodes are plotted against the environment steps collected (``total_steps``), the x axis of the paper's
figures; gradient updates against the update count, as block means of :data:`UPDATE_BLOCK` updates, since a row
per update (160k of them in the paper's run) would make the files large and TensorBoard slow. On ``--resume``
the learner offers only rows past those already written, so the event files (TensorBoard reads every file in
the folder) hold no point twice.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol

from minitaur_hil.safety.reasons import ReasonCode

log = logging.getLogger(__name__)

__all__ = ["TENSORBOARD_DIR", "UPDATE_BLOCK", "TensorBoardLog", "open_tensorboard"]

TENSORBOARD_DIR = "tensorboard"
#: Gradient updates averaged into one point of the ``update/*`` scalars.
UPDATE_BLOCK = 100
#: Episodes in the moving window of the fall and trip rates.
RATE_WINDOW = 20

# As evaluate counts them: a fall is a tip-over, a trip any other watchdog stop (joint_limit, a lost pose, a
# timeout); the time limit is neither.
_FALLS = frozenset({ReasonCode.FALL_TILT, ReasonCode.FALL_HEIGHT, ReasonCode.ROLL_LIMIT})

# (metrics.csv column, TensorBoard tag) for each episode row, plotted against total_steps.
_EPISODE_TAGS = (
    ("return", "episode/return"),
    ("speed_m_s", "episode/speed_m_s"),
    ("forward_m", "episode/forward_m"),
    ("steps", "episode/length_steps"),
    ("policy_age_s", "episode/policy_age_s"),
    ("alpha", "sac/alpha"),
    ("entropy", "sac/entropy"),
)
# updates.csv columns averaged per block, plotted against the update count.
_UPDATE_TAGS = (
    "critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "target_entropy", "q1", "q2", "q_pi",
    "target_q", "update_time_s",
)  # fmt: skip


class _Writer(Protocol):
    def add_scalar(self, tag: str, scalar_value: float, global_step: int) -> None: ...
    def flush(self) -> None: ...
    def close(self) -> None: ...


def open_tensorboard(run_root: Path, enabled: bool = True) -> TensorBoardLog | None:
    """The run's TensorBoard view, or None when turned off or the ``tensorboard`` package is not installed."""
    if not enabled:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # torch's writer needs the tensorboard package (the optional extra)
        log.info("no TensorBoard event files: pip install tensorboard (metrics.csv is written as always)")
        return None
    return TensorBoardLog(SummaryWriter(log_dir=str(run_root / TENSORBOARD_DIR), flush_secs=10))


class TensorBoardLog:
    """Scalars of episodes and updates; every method is a no-op after a write failed."""

    def __init__(self, writer: _Writer) -> None:
        self._writer: _Writer | None = writer
        self._ends: deque[str] = deque(maxlen=RATE_WINDOW)
        self._block: dict[str, list[float]] = {tag: [] for tag in _UPDATE_TAGS}
        self._block_count = 0

    @property
    def active(self) -> bool:
        return self._writer is not None

    def episode(self, row: Mapping[str, Any]) -> None:
        """One metrics.csv row: its scalars, and the fall and trip rates of the last RATE_WINDOW episodes."""
        step = int(row["total_steps"])
        self._ends.append(str(row.get("end_reason", "")))
        scalars = {tag: row.get(column) for column, tag in _EPISODE_TAGS}
        n = len(self._ends)
        scalars["episode/fall_rate"] = sum(_is_fall(e) for e in self._ends) / n
        scalars["episode/trip_rate"] = sum(_is_trip(e) for e in self._ends) / n
        scalars["episode/joint_limit_rate"] = sum(e == ReasonCode.JOINT_LIMIT for e in self._ends) / n
        self._write(scalars, step)

    def update(self, index: int, metrics: Mapping[str, float]) -> None:
        """One gradient update (numbered from 1); a point per tag every UPDATE_BLOCK updates."""
        for tag in _UPDATE_TAGS:
            value = metrics.get(tag)
            if value is not None and math.isfinite(float(value)):
                self._block[tag].append(float(value))
        self._block_count += 1
        if self._block_count < UPDATE_BLOCK:
            return
        means = {f"update/{tag}": sum(v) / len(v) for tag, v in self._block.items() if v}
        if "update/entropy" in means and "update/target_entropy" in means:
            means["update/entropy_minus_target"] = means["update/entropy"] - means["update/target_entropy"]
        self._block = {tag: [] for tag in _UPDATE_TAGS}
        self._block_count = 0
        self._write(means, index)

    def flush(self) -> None:
        if self._writer is not None:
            try:
                self._writer.flush()
            except OSError as exc:
                self._fail(exc)

    def close(self) -> None:
        writer, self._writer = self._writer, None
        if writer is not None:
            try:
                writer.close()
            except OSError as exc:
                log.warning("closing the TensorBoard event file failed: %s", exc)

    def _write(self, scalars: Mapping[str, Any], step: int) -> None:
        if self._writer is None:
            return
        try:
            for tag, value in scalars.items():
                if value is None or value == "":
                    continue
                number = float(value)
                if math.isfinite(number):
                    self._writer.add_scalar(tag, number, step)
        except (OSError, TypeError, ValueError) as exc:
            self._fail(exc)

    def _fail(self, exc: BaseException) -> None:
        log.warning("TensorBoard event files turned off for this run (metrics.csv goes on): %s", exc)
        writer, self._writer = self._writer, None
        if writer is not None:
            try:
                writer.close()
            except OSError:
                pass


def _is_fall(end_reason: str) -> bool:
    return end_reason in _FALLS


def _is_trip(end_reason: str) -> bool:
    """A watchdog stop that is neither a fall nor the time limit."""
    return bool(end_reason) and end_reason != ReasonCode.TIME_LIMIT and end_reason not in _FALLS
