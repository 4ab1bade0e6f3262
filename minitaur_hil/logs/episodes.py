"""Per-episode arrays from logs: what the learner needs to rebuild its replay buffer from ``episodes/``.

Steps are matched by the ``step`` field: ``/observation`` step k is s_k (T+1 of them, the last is s_T),
``/action`` and ``/reward`` step k are a_k and r_k. Only the prefix of steps that is complete on every
channel is returned, so a dropped message or a crash never produces a wrong transition; such an episode has
``complete == False``. The field names follow ``minitaur_hil.system.episode.Episode``.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from minitaur_hil.logs import channels
from minitaur_hil.logs.reader import EpisodeSpan, LogFile, LoggedMessage, log_files, read_episode

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
B = npt.NDArray[np.bool_]

_TOPICS = (
    channels.OBSERVATION,
    channels.ACTION,
    channels.REWARD,
    channels.MOCAP,
    channels.SAFETY,
    channels.EPISODE,
)


@dataclass
class EpisodeArrays:
    """One episode of T steps as arrays.

    ``reward`` is None when the collector logged no ``/reward`` (rewards are then computed by the learner
    from the mocap track). ``policy_input`` is None when it was not logged.
    """

    index: int
    path: Path
    t_ns: I64  # (T+1,) step times (log time of each observation), ns on the common clock
    observation: F32  # (T+1, 12)
    policy_input: F32 | None  # (T+1, D)
    action: F32  # (T, 8)
    reward: F32 | None  # (T,)
    terminated: bool
    truncated: bool
    end_reason: str
    complete: bool  # every step from 0 to T was present and the episode's end marker was read
    summary: dict[str, Any] = field(default_factory=dict)
    mocap_t: F64 = field(default_factory=lambda: np.zeros(0))  # (M,) seconds
    mocap_pos: F64 = field(default_factory=lambda: np.zeros((0, 3)))  # (M, 3) metres
    mocap_tracked: B = field(default_factory=lambda: np.zeros(0, dtype=bool))
    safety_events: list[dict[str, Any]] = field(default_factory=list)

    @property
    def steps(self) -> int:
        return int(self.action.shape[0])

    @property
    def t(self) -> F64:
        """Step times in seconds (float64)."""
        return self.t_ns.astype(np.float64) / 1e9

    @property
    def next_observation(self) -> F32:
        """s_{k+1} for each step k: ``observation[1:]``."""
        return self.observation[1:]

    def transitions(self, *, use_policy_input: bool = True) -> dict[str, Any]:
        """The six arrays ``ReplayBuffer.add_episode`` takes, by field name.

        States are the policy input when logged (and ``use_policy_input``), else the 12-d observation.
        ``terminated`` / ``truncated`` are scalars: they mark the last transition only.

        :raises ValueError: when the episode has no rewards logged or no complete step.
        """
        if self.reward is None:
            raise ValueError(f"episode {self.index} in {self.path.name} has no /reward messages")
        if self.steps == 0:
            raise ValueError(f"episode {self.index} in {self.path.name} has no complete step")
        states = self.policy_input if use_policy_input and self.policy_input is not None else self.observation
        return {
            "obs": states[:-1],
            "actions": self.action,
            "rewards": self.reward,
            "next_obs": states[1:],
            "terminated": self.terminated,
            "truncated": self.truncated,
        }


def _floats(values: list[Any]) -> F32:
    """Rows of floats (None = NaN, as written for non-finite values) as a 2-d float32 array."""
    if not values:
        return np.zeros((0, 0), dtype=np.float32)
    return np.asarray([[np.nan if v is None else v for v in row] for row in values], dtype=np.float32)


def _by_step(messages: list[LoggedMessage]) -> dict[int, LoggedMessage]:
    out: dict[int, LoggedMessage] = {}
    for message in messages:
        step = message.data.get("step")
        if isinstance(step, int):
            out[step] = message  # a repeated step keeps the latest message
    return out


def _belongs(message: LoggedMessage, span: EpisodeSpan) -> bool:
    episode = message.data.get("episode")
    if isinstance(episode, int):
        return episode == span.index
    return span.contains(message.log_time_ns)


def _episode_arrays(log: LogFile, span: EpisodeSpan) -> EpisodeArrays:
    def pick(topic: str) -> list[LoggedMessage]:
        return [m for m in log.messages.get(topic, []) if _belongs(m, span)]

    obs, actions, rewards = (
        _by_step(pick(t)) for t in (channels.OBSERVATION, channels.ACTION, channels.REWARD)
    )
    has_reward = bool(rewards)
    n_obs = 0
    while n_obs in obs:
        n_obs += 1
    steps = 0
    while steps + 1 < n_obs and steps in actions and (not has_reward or steps in rewards):
        steps += 1
    observation_rows = [obs[k].data["obs"] for k in range(steps + 1)] if n_obs else []
    input_rows = [obs[k].data.get("policy_input") for k in range(steps + 1)] if n_obs else []
    summary = dict(span.summary)
    ended = span.end_ns is not None
    complete = ended and steps + 1 == len(obs) and steps == len(actions)
    terminated = bool(summary.get("terminated", False)) if ended else False
    truncated = bool(summary.get("truncated", not terminated)) if ended else True
    if not complete:  # a cut episode bootstraps at its last kept step: it is not a terminal state
        terminated, truncated = False, True
    mocap = [m.data for m in pick(channels.MOCAP)]
    mocap_times = [m.log_time_ns for m in pick(channels.MOCAP)]
    return EpisodeArrays(
        index=span.index,
        path=log.path,
        t_ns=np.asarray([obs[k].log_time_ns for k in range(steps + 1)] if n_obs else [], dtype=np.int64),
        observation=_floats(observation_rows),
        policy_input=(
            _floats(input_rows) if input_rows and all(r is not None for r in input_rows) else None  # type: ignore[arg-type]
        ),
        action=_floats([actions[k].data["action"] for k in range(steps)]),
        reward=(
            np.asarray(
                [np.nan if (r := rewards[k].data["reward"]) is None else r for k in range(steps)], np.float32
            )
            if has_reward
            else None
        ),
        terminated=terminated,
        truncated=truncated,
        end_reason=str(summary.get("end_reason", summary.get("reason", "")) if ended else "log cut short"),
        complete=complete,
        summary=summary,
        mocap_t=np.asarray(mocap_times, dtype=np.float64) / 1e9,
        mocap_pos=_floats([m.get("pos", [None] * 3) for m in mocap]).astype(np.float64).reshape(-1, 3),
        mocap_tracked=np.asarray([bool(m.get("tracked", False)) for m in mocap], dtype=bool),
        safety_events=[m.data for m in pick(channels.SAFETY)],
    )


def episodes_in_file(path: Path | str) -> list[EpisodeArrays]:
    """Every episode in one log file (a per-N file holds several)."""
    log = read_episode(path, topics=_TOPICS)
    return [_episode_arrays(log, span) for span in log.episodes]


def iter_episode_arrays(run: Path | str, *, include_partial: bool = False) -> Iterator[EpisodeArrays]:
    """Yield the episodes of a run directory (or its ``episodes/`` folder) in file order.

    :param include_partial: also read ``.part`` files (a crash not yet recovered); their cut episodes come
        back with ``complete == False`` and ``truncated == True``.
    """
    for path in log_files(run, include_partial=include_partial):
        yield from episodes_in_file(path)
