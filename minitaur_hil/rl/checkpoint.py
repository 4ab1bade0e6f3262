"""Checkpoints of the learner: written atomically, loaded with ``torch.load(weights_only=True)``.

A checkpoint holds the agent (policy, critics, target critics, log alpha, the Adam state of every objective
including the temperature's, the agent's sampling generator and update count), the global RNG states of torch
(CPU and CUDA), numpy and Python, the caller's counters (env steps, episodes, ...), the replay buffer's counters
and sampler state, and the config with its hash. The replay's contents are copied only on request
(``replay_contents``, the gymnasium trainer's choice): the robot's training refills the buffer from its durable
episode store instead. Loading it into a fresh process continues bit for bit.
"""

from __future__ import annotations

import random
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from minitaur_hil.rl._durable import atomic_open
from minitaur_hil.rl.config import SACConfig

if TYPE_CHECKING:
    from minitaur_hil.rl.replay import ReplayBuffer
    from minitaur_hil.rl.sac import SACAgent

CHECKPOINT_FORMAT = "minitaur-hil-sac-checkpoint"
CHECKPOINT_VERSION = 1


@dataclass
class CheckpointInfo:
    """What :func:`load_checkpoint` returns besides restoring the agent in place."""

    counters: dict[str, int]
    config: SACConfig
    config_hash: str
    replay_state: dict[str, Any] | None
    extra: dict[str, Any] = field(default_factory=dict)


def rng_state() -> dict[str, Any]:
    """Global RNG states of torch, numpy and Python, as weights-only-loadable values."""
    np_state = np.random.get_state(legacy=True)
    assert isinstance(np_state, tuple)
    name, keys, pos, has_gauss, cached = np_state
    py_version, py_internal, py_gauss = random.getstate()
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "name": str(name),
            "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": {"version": int(py_version), "internal": list(py_internal), "gauss": py_gauss},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():  # type: ignore[no-untyped-call]
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Inverse of :func:`rng_state`."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    keys = n["keys"].cpu().numpy().astype(np.uint32)
    np.random.set_state((n["name"], keys, n["pos"], n["has_gauss"], n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["internal"]), p["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])


def save_checkpoint(
    path: str | Path,
    agent: SACAgent,
    *,
    replay: ReplayBuffer | None = None,
    replay_contents: bool = False,
    counters: Mapping[str, int] | None = None,
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write a checkpoint atomically (temp file in the same folder, fsync, rename, fsync of the folder).

    :param counters: the caller's integer counters, e.g. ``{"env_steps": ..., "episodes": ...}`` (the episode
        count also drives the first-episodes action smoothing, so it must survive a restart).
    :param replay_contents: also store the replay's transitions (:meth:`ReplayBuffer.contents`).
    :param extra: further weights-only-loadable values (tensors, numbers, strings, lists, dicts).
    """
    payload: dict[str, Any] = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "config": agent.cfg.to_dict(),
        "config_hash": agent.cfg.config_hash(),
        "dims": [agent.obs_dim, agent.act_dim],
        "agent": agent.state_dict(),
        "rng": rng_state(),
        "counters": {k: int(v) for k, v in (counters or {}).items()},
        "replay": replay.state_dict() if replay is not None else None,
        "extra": dict(extra or {}),
    }
    if replay is not None and replay_contents:
        payload["replay_contents"] = {k: torch.from_numpy(v) for k, v in replay.contents().items()}
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(out) as f:
        torch.save(payload, f)
    return out


def load_checkpoint(
    path: str | Path,
    agent: SACAgent,
    *,
    replay: ReplayBuffer | None = None,
    restore_rng: bool = True,
    strict_config: bool = True,
) -> CheckpointInfo:
    """Restore ``agent`` (and the replay's sampler, the global RNGs) from a checkpoint, weights-only.

    :param replay: its sampler state is restored; its contents too when the checkpoint carries them, else it
        must already hold (refilled by the caller) at least the transitions the checkpoint saw.
    :param strict_config: refuse a checkpoint whose config hash differs from the agent's.
    :raises ValueError: for a file of another format, other dimensions or (strict) another config.
    """
    # RNG states and the generator state are CPU byte tensors whatever the agent's device; the agent's
    # tensors are copied onto its device by load_state_dict.
    payload = torch.load(Path(path), map_location="cpu", weights_only=True)
    if payload.get("format") != CHECKPOINT_FORMAT or payload.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{path}: not a {CHECKPOINT_FORMAT} v{CHECKPOINT_VERSION} file")
    if list(payload["dims"]) != [agent.obs_dim, agent.act_dim]:
        raise ValueError(f"{path}: dims {payload['dims']} != agent's {[agent.obs_dim, agent.act_dim]}")
    if strict_config and payload["config_hash"] != agent.cfg.config_hash():
        raise ValueError(f"{path}: config hash {payload['config_hash']} != agent's {agent.cfg.config_hash()}")
    agent.load_state_dict(payload["agent"])
    if restore_rng:
        set_rng_state(payload["rng"])
    if replay is not None and payload.get("replay_contents") is not None:
        replay.restore({k: v.numpy() for k, v in payload["replay_contents"].items()})
    if replay is not None and payload["replay"] is not None:
        replay.load_state_dict(payload["replay"])
    return CheckpointInfo(
        counters=dict(payload["counters"]),
        config=SACConfig.from_dict(payload["config"]),
        config_hash=str(payload["config_hash"]),
        replay_state=payload["replay"],
        extra=dict(payload["extra"]),
    )
