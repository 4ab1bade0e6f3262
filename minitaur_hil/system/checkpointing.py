"""The run checkpoint: ``rl.checkpoint`` (agent, targets, every optimiser, log alpha, generators, global RNG
states, replay sampler state) plus the learner's counters and the trainer's own state.

The replay's contents are not in the checkpoint: they are the run's durable replay (``replay/``), from which
the learner rebuilds the buffer in arrival order up to the number of episodes the checkpoint had seen, before
the sampler state is restored on top.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from minitaur_hil.durable import copy_atomic
from minitaur_hil.exit_codes import ExitCode
from minitaur_hil.system.episode_loop import TrainerError
from minitaur_hil.system.rundir import RunDir

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from minitaur_hil.rl.replay import ReplayBuffer
    from minitaur_hil.rl.sac import SACAgent


def save_run_checkpoint(
    run: RunDir, agent: SACAgent, replay: ReplayBuffer, counters: dict[str, int], keep_every: int,
    extra: dict[str, Any],
) -> Path:  # fmt: skip
    """Write ``checkpoints/latest.pt``; every ``keep_every`` episodes also keep a copy ``episode_N.pt``."""
    from minitaur_hil.rl.checkpoint import save_checkpoint

    target = save_checkpoint(
        run.checkpoint_latest,
        agent,
        replay=replay,
        counters=counters,
        extra={"trainer_json": json.dumps(extra, sort_keys=True)},
    )
    episodes = counters["episodes"]
    if episodes and episodes % keep_every == 0:
        copy_atomic(target, target.with_name(f"episode_{episodes:06d}.pt"))
    return target


class RunCheckpointError(TrainerError, ValueError):
    """A run checkpoint that cannot be used: a configuration-class error (exit code 2) naming the file and
    what to do. Also a ``ValueError``, as callers of :func:`load_run_checkpoint` have always caught."""

    def __init__(self, message: str) -> None:
        super().__init__(message, exit_code=ExitCode.USAGE)


def _brief(exc: BaseException) -> str:
    """``Type: first sentence`` of an exception, at most 120 characters (torch's messages run to paragraphs)."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    if ". " in text:
        text = text[: text.index(". ")]
    text = text if len(text) <= 120 else text[:117] + "..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _what_to_do(run: RunDir, stored_episodes: int) -> str:
    kept = sorted(run.checkpoints.glob("episode_*.pt"))
    restore = (
        f"copy a kept checkpoint over it (newest: {kept[-1].name})" if kept else "restore it from a backup"
    )
    return (
        f"Nothing was changed: the {stored_episodes} stored episodes in {run.replay} are intact. "
        f"To go on, {restore}, or move it aside and --resume again to train a fresh agent on the stored episodes."
    )


def load_run_checkpoint(
    run: RunDir, agent: SACAgent, replay: ReplayBuffer, stored_episodes: int, rebuild: Callable[[int], int]
) -> tuple[dict[str, int], dict[str, Any]]:
    """Restore ``agent`` and ``replay`` from the run's latest checkpoint; returns the checkpoint's counters and
    the trainer's extra state.

    ``rebuild(n)`` fills ``replay`` from the first ``n`` of the ``stored_episodes`` durable episodes and returns
    how many of them it had to leave out as unusable (it warns about each); the checkpoint's sampling state,
    which belongs to the fuller buffer, is then not restored, with a warning.

    :raises FileNotFoundError: when the run has no checkpoint.
    :raises RunCheckpointError: for a damaged or foreign file, a checkpoint of another SAC config, or one the
        durable replay cannot back.
    """
    from minitaur_hil.rl.checkpoint import load_checkpoint

    path = run.checkpoint_latest
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}: nothing to resume")
    try:
        info = load_checkpoint(path, agent)
        counters = {str(k): int(v) for k, v in info.counters.items()}
        extra: dict[str, Any] = json.loads(str(info.extra.get("trainer_json", "{}")))
    except Exception as exc:  # torch.load raises many types (unpickling, zip, EOF) for a damaged file
        raise RunCheckpointError(
            f"{path} is not a loadable run checkpoint ({_brief(exc)}). {_what_to_do(run, stored_episodes)}"
        ) from exc
    applied = counters.get("inbox_applied", -1)
    if not 0 <= applied <= stored_episodes:
        raise RunCheckpointError(
            f"{path} has seen {applied} episodes but the durable replay {run.replay} holds "
            f"{stored_episodes}: it belongs to another run, or stored episodes were removed. "
            f"{_what_to_do(run, stored_episodes)}"
        )
    left_out = rebuild(applied)
    if info.replay_state is not None:
        try:
            replay.load_state_dict(info.replay_state)
        except ValueError as exc:
            if not left_out:
                raise RunCheckpointError(
                    f"{path} does not match the durable replay {run.replay}: {exc}. "
                    f"{_what_to_do(run, stored_episodes)}"
                ) from exc
            log.warning(
                "%d stored episode(s) of %s could not be used and are left out (see the warnings above; the files "
                "are kept as they are): the replay holds fewer transitions than %s saw, so its sampling order "
                "starts afresh (%s)",
                left_out,
                run.replay,
                path,
                exc,
            )
    return counters, extra
