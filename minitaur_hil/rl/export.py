"""Policy export for the robot: the actor's weights and specs in one .npz file (never pickle).

The file holds plain float32 arrays ``trunk.K.weight`` / ``trunk.K.bias`` (torch layout: (out, in)),
``mean.*`` and ``log_std.*``, and ``meta``: UTF-8 JSON bytes as a uint8 array with the format name and
version, the observation and action specs, the config hash, the layer sizes and the activation.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from minitaur_hil.rl._durable import atomic_open
from minitaur_hil.rl.numpy_policy import POLICY_FORMAT, POLICY_FORMAT_VERSION

if TYPE_CHECKING:
    from minitaur_hil.rl.sac import SACAgent


def policy_arrays(
    agent: SACAgent,
    obs_spec: Mapping[str, Any],
    action_spec: Mapping[str, Any],
    config_hash: str,
) -> dict[str, np.ndarray]:
    """The exported policy as named little-endian arrays (``meta`` is UTF-8 JSON as uint8).

    The same mapping is what :func:`export_policy` writes; it can also be sent over a link as msgpack raw
    array bytes and loaded on the robot with :meth:`NumpyPolicy.from_arrays`.
    """
    actor = agent.actor
    arrays: dict[str, np.ndarray] = {}
    linear_idx = 0
    hidden: list[int] = []
    for module in actor.trunk:
        weight = getattr(module, "weight", None)
        bias = getattr(module, "bias", None)
        if weight is None or bias is None:
            continue
        arrays[f"trunk.{linear_idx}.weight"] = weight.detach().cpu().numpy().astype("<f4")
        arrays[f"trunk.{linear_idx}.bias"] = bias.detach().cpu().numpy().astype("<f4")
        hidden.append(int(weight.shape[0]))
        linear_idx += 1
    for head in ("mean", "log_std"):
        layer = getattr(actor, head)
        arrays[f"{head}.weight"] = layer.weight.detach().cpu().numpy().astype("<f4")
        arrays[f"{head}.bias"] = layer.bias.detach().cpu().numpy().astype("<f4")
    obs_spec = {"dim": agent.obs_dim, **dict(obs_spec)}
    action_spec = {"dim": agent.act_dim, **dict(action_spec)}
    if obs_spec["dim"] != agent.obs_dim or action_spec["dim"] != agent.act_dim:
        raise ValueError("obs_spec/action_spec 'dim' disagree with the agent")
    meta = {
        "format": POLICY_FORMAT,
        "version": POLICY_FORMAT_VERSION,
        "obs_spec": obs_spec,
        "action_spec": action_spec,
        "config_hash": config_hash,
        "hidden_sizes": hidden,
        "activation": "relu",
        "squash": "tanh",
        "log_std_range": [actor.log_std_min, actor.log_std_max],
        "num_updates": agent.num_updates,
    }
    arrays["meta"] = np.frombuffer(json.dumps(meta, sort_keys=True).encode(), dtype=np.uint8)
    return arrays


def export_policy(
    agent: SACAgent,
    path: str | Path,
    obs_spec: Mapping[str, Any],
    action_spec: Mapping[str, Any],
    config_hash: str,
) -> Path:
    """Write the agent's policy to ``path`` atomically and return the path.

    :param obs_spec: JSON-able description of the observation (at least ``dim``; e.g. names, history length).
    :param action_spec: JSON-able description of the action (at least ``dim``; optional ``low``/``high`` lists
        used by :meth:`NumpyPolicy.env_action` to rescale from [-1, 1]).
    :param config_hash: hash of the run's effective config, checked by the robot against its handshake.
    """
    arrays = policy_arrays(agent, obs_spec, action_spec, config_hash)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(out) as f:
        np.savez(f, **arrays)  # type: ignore[arg-type]  # numpy stubs read ** as allow_pickle
    return out
