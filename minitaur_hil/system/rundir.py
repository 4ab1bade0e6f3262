"""The run directory (docs/DESIGN.md §9)::

runs/<name>/
  config.toml        the effective robot and training config, with the run's config hash
  calibration.toml   the calibration in force
  episodes/          one MCAP log per episode (written by the collector)
  replay/            the durable replay: every accepted episode, one msgpack envelope each
  checkpoints/       latest.pt (+ every N episodes), loaded weights-only
  policy/            latest.npz, the exported actor the collectors run; steps_NNNNNNN.npz, kept snapshots
  metrics.csv        one row per episode; updates.csv one row per gradient step
  spool/<collector>/ episodes a collector has not yet had acknowledged
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

__all__ = ["RunDir", "RunDirError", "run_policy_files"]


class RunDirError(ValueError):
    """The run directory cannot be used as asked (a configuration error: exit 2); nothing was written."""


@dataclass(frozen=True)
class RunDir:
    root: Path

    def check(self, *, new_run: bool) -> None:
        """Refuse, before anything is written, a directory that is not a run's or holds something else where
        the run keeps its files: a regular file for ``episodes/``, a folder for ``metrics.csv``, and (for a
        ``new_run`` of `train` or `learn`) a run's logs or data without the ``config.toml`` that says whose.

        :raises RunDirError: naming the path and what to do.
        """
        if self.root.exists() and not self.root.is_dir():
            raise RunDirError(f"--run-dir {self.root} is a file, not a directory: choose another --run-dir")
        for folder in (self.episodes, self.replay, self.checkpoints, self.policy_dir, self.root / "spool"):
            if folder.exists() and not folder.is_dir():
                raise RunDirError(
                    f"{folder} is a file where a run keeps its folder {folder.name}/: this is not a run directory "
                    "of minitaur-hil; choose another --run-dir"
                )
        for file in (self.config, self.calibration, self.metrics, self.updates):
            if file.exists() and not file.is_file():
                raise RunDirError(
                    f"{file} is not a regular file: this is not a run directory of minitaur-hil; choose another "
                    "--run-dir"
                )
        if new_run and not self.config.exists():
            found = [p.name for p in (self.metrics, self.updates, self.checkpoint_latest) if p.exists()]
            found += [
                f"{d.name}/" for d in (self.replay, self.checkpoints) if d.is_dir() and any(d.iterdir())
            ]
            if found:
                raise RunDirError(
                    f"{self.root} holds {', '.join(found)} but no config.toml: not a run this tool started (or one "
                    "whose config.toml is lost), and a new run would append to it. Choose another --run-dir"
                )

    def create(self) -> RunDir:
        for sub in (self.episodes, self.replay, self.checkpoints, self.policy_dir):
            sub.mkdir(parents=True, exist_ok=True)
        return self

    @property
    def config(self) -> Path:
        return self.root / "config.toml"

    @property
    def calibration(self) -> Path:
        return self.root / "calibration.toml"

    @property
    def episodes(self) -> Path:
        return self.root / "episodes"

    @property
    def replay(self) -> Path:
        return self.root / "replay"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def checkpoint_latest(self) -> Path:
        return self.checkpoints / "latest.pt"

    @property
    def policy_dir(self) -> Path:
        return self.root / "policy"

    @property
    def policy_latest(self) -> Path:
        return self.policy_dir / "latest.npz"

    def policy_snapshot(self, env_steps: int) -> Path:
        return self.policy_dir / f"steps_{env_steps:07d}.npz"

    def policy_snapshots(self) -> list[tuple[int, Path]]:
        """The kept policy snapshots as (collected steps, file), in step order."""
        found = []
        for path in self.policy_dir.glob("steps_*.npz"):
            digits = path.stem.removeprefix("steps_")
            if digits.isdigit():
                found.append((int(digits), path))
        return sorted(found)

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.csv"

    @property
    def updates(self) -> Path:
        return self.root / "updates.csv"

    def spool(self, collector_id: str) -> Path:
        return self.root / "spool" / collector_id


def run_policy_files(run_dir: Path, every_snapshot: bool) -> list[tuple[str, int | None, Path]]:
    """The policies of a training run: its latest, or every kept snapshot (in step order) then the latest.

    :raises ValueError: when the run holds no exported policy.
    """
    run = RunDir(run_dir)
    found: list[tuple[str, int | None, Path]] = []
    if every_snapshot:
        found = [(str(path), steps, path) for steps, path in run.policy_snapshots()]
    if run.policy_latest.exists():
        found.append((str(run.policy_latest), _latest_steps(run_dir), run.policy_latest))
    if not found:
        raise ValueError(f"{run_dir} holds no exported policy (policy/latest.npz): has it trained yet?")
    return found


def _latest_steps(run_dir: Path) -> int | None:
    """The collected steps of the run's last metrics row (what policy/latest.npz was trained on)."""
    from minitaur_hil.system.metrics import read_csv

    path = run_dir / "metrics.csv"
    try:
        rows = read_csv(path) if path.exists() else []
        return int(float(rows[-1]["total_steps"])) if rows else None
    except (OSError, ValueError, KeyError, TypeError):
        return None
