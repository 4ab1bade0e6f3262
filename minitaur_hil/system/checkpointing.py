"""The run checkpoint: agent (weights, targets, every optimiser, log alpha, its generator), replay sampling
state, counters and the trainer's own state, written atomically and loaded weights-only.

The replay's contents are not in the checkpoint: they are the run's durable replay (``replay/``), from which
the learner rebuilds the buffer in arrival order up to the number of episodes the checkpoint had seen.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from minitaur_hil.system.learner import Learner

CHECKPOINT_FORMAT = 1


def save_run_checkpoint(learner: Learner, extra: dict[str, Any]) -> Path:
    import torch

    state = {
        "format": CHECKPOINT_FORMAT,
        "agent": learner.agent.state_dict(),
        "replay": learner.replay.state_dict(),
        "counters": dict(learner.counters),
        "torch_rng": torch.get_rng_state(),
        "extra_json": json.dumps(extra, sort_keys=True),
    }
    target = learner.run.checkpoint_latest
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=".tmp-", suffix=".pt")
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(state, fh)
            fh.flush()
            os.fsync(fh.fileno())
        Path(tmp).replace(target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    episodes = learner.counters["episodes"]
    if episodes and episodes % learner.train.checkpoint_keep_every == 0:
        shutil.copyfile(target, target.with_name(f"episode_{episodes:06d}.pt"))
    return target


def load_run_checkpoint(learner: Learner) -> dict[str, Any]:
    """Restore ``learner`` from its run's latest checkpoint; returns the trainer's extra state.

    :raises FileNotFoundError: when the run has no checkpoint.
    :raises ValueError: for a checkpoint of another format, or one the durable replay cannot back.
    """
    import torch

    path = learner.run.checkpoint_latest
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}: nothing to resume")
    try:
        state = torch.load(path, map_location=learner.agent.device, weights_only=True)
    except Exception as exc:  # a truncated or foreign file: say which, never unpickle anything
        raise ValueError(f"{path} is not a loadable checkpoint: {exc}") from exc
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a minitaur-hil run checkpoint of format {CHECKPOINT_FORMAT}")
    counters = {str(k): int(v) for k, v in state["counters"].items()}
    applied = counters["inbox_applied"]
    if applied > len(learner.inbox):
        raise ValueError(
            f"checkpoint has seen {applied} episodes but the durable replay holds {len(learner.inbox)}"
        )
    learner.agent.load_state_dict(state["agent"])
    learner.replay_from_inbox(applied)
    learner.replay.load_state_dict(state["replay"])
    learner.counters.update(counters)
    torch.set_rng_state(state["torch_rng"])
    extra: dict[str, Any] = json.loads(state["extra_json"])
    return extra
