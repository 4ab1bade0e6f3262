"""The run checkpoint: ``rl.checkpoint`` (agent, targets, every optimiser, log alpha, generators, global RNG
states, replay sampler state) plus the learner's counters and the trainer's own state.

The replay's contents are not in the checkpoint: they are the run's durable replay (``replay/``), from which
the learner rebuilds the buffer in arrival order up to the number of episodes the checkpoint had seen, before
the sampler state is restored on top.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from minitaur_hil.system.learner import Learner


def save_run_checkpoint(learner: Learner, extra: dict[str, Any]) -> Path:
    from minitaur_hil.rl.checkpoint import save_checkpoint

    target = save_checkpoint(
        learner.run.checkpoint_latest,
        learner.agent,
        replay=learner.replay,
        counters=learner.counters,
        extra={"trainer_json": json.dumps(extra, sort_keys=True)},
    )
    episodes = learner.counters["episodes"]
    if episodes and episodes % learner.train.checkpoint_keep_every == 0:
        shutil.copyfile(target, target.with_name(f"episode_{episodes:06d}.pt"))
    return target


def load_run_checkpoint(learner: Learner) -> dict[str, Any]:
    """Restore ``learner`` from its run's latest checkpoint; returns the trainer's extra state.

    :raises FileNotFoundError: when the run has no checkpoint.
    :raises ValueError: for a checkpoint of another format or SAC config, or one the durable replay cannot back.
    """
    from minitaur_hil.rl.checkpoint import load_checkpoint

    path = learner.run.checkpoint_latest
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}: nothing to resume")
    try:
        info = load_checkpoint(path, learner.agent)
    except (ValueError, KeyError, RuntimeError, EOFError, OSError) as exc:  # a truncated or foreign file
        raise ValueError(f"{path} is not a loadable run checkpoint: {exc}") from exc
    counters = {str(k): int(v) for k, v in info.counters.items()}
    applied = counters.get("inbox_applied", -1)
    if not 0 <= applied <= len(learner.inbox):
        raise ValueError(
            f"checkpoint has seen {applied} episodes but the durable replay holds {len(learner.inbox)}"
        )
    learner.replay_from_inbox(applied)
    if info.replay_state is not None:
        learner.replay.load_state_dict(info.replay_state)
    learner.counters.update(counters)
    extra: dict[str, Any] = json.loads(str(info.extra.get("trainer_json", "{}")))
    return extra
