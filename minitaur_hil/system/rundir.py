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


@dataclass(frozen=True)
class RunDir:
    root: Path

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
        return int(rows[-1]["total_steps"]) if rows else None
    except (OSError, ValueError, KeyError, TypeError):
        return None
