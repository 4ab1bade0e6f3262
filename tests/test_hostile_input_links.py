"""Issue 14: hostile and broken input against the learner job, over its real sockets and through its handlers.

No message, however malformed, may stop `learn`; a full disk stops the acknowledgements, not the learner; a
stop before an episode's first step is a clean operator stop. The fuzz test drives the handlers the sockets
feed (the fast path) with random and mutated valid messages; the smoke test puts garbage on all three ports.
"""

from __future__ import annotations

import errno
import logging
import os
import random
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any, Self

import numpy as np
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from typer.testing import CliRunner

from minitaur_hil.cli.main import app
from minitaur_hil.config import config_hash, load_robot_config
from minitaur_hil.system import spool as spool_module
from minitaur_hil.system.config import TrainConfig
from minitaur_hil.system.learner_job import LearnerIntake, LearnerJobStatus, serve_learner
from minitaur_hil.system.metrics import read_csv
from minitaur_hil.system.pose_store import PoseStores
from minitaur_hil.system.rundir import RunDir
from minitaur_hil.system.spool import Inbox, Spool
from minitaur_hil.system.wire import ALLOWED_DTYPES, PROTOCOL_VERSION, pack, unpack
from minitaur_hil.system.zmq_clients import CollectorClient, PosePublisher
from minitaur_hil.system.zmq_link import LearnerServer, LinkRefusedError
from tests.helpers import SMALL_SAC, hello, ipc_endpoints, make_learner, raw_dealer, synthetic_episode

TRAIN = TrainConfig(seed=3, sac=SMALL_SAC, torch_threads=1)


class LearnerThread:
    """`serve_learner` (the `learn` command's job) in a thread on ipc endpoints; its status as it goes."""

    def __init__(self, tmp_path: Path) -> None:
        self.eps = ipc_endpoints(tmp_path)
        self.run = RunDir(tmp_path / "run")
        self.robot = load_robot_config(None)
        self.cfg_hash = config_hash(self.robot)
        self.status: LearnerJobStatus | None = None
        self.error: BaseException | None = None
        self._changed = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._main, daemon=True)

    def _main(self) -> None:
        try:
            serve_learner(
                self.run,
                self.robot,
                TRAIN,
                self.cfg_hash,
                self.eps,
                stop=self._stop,
                on_status=self._on_status,
            )
        except BaseException as exc:  # noqa: BLE001 - the test says how it died
            self.error = exc
        with self._changed:
            self._changed.notify_all()

    def _on_status(self, status: LearnerJobStatus) -> None:
        with self._changed:
            self.status = status
            self._changed.notify_all()

    def wait(
        self,
        what: str,
        until: Callable[[LearnerJobStatus], bool],
        tick: Callable[[], object] | None = None,
        timeout_s: float = 30.0,
    ) -> LearnerJobStatus:
        """Wait until ``until(status)`` holds (calling ``tick`` between looks); fail if the learner died."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.error is not None:
                raise AssertionError(
                    f"the learner died while waiting for {what}: {self.error!r}"
                ) from self.error
            status = self.status
            if status is not None and until(status):
                return status
            if tick is not None:
                tick()
            with self._changed:  # the learner's next status (every loop of ~10 ms) paces the ticks
                self._changed.wait(0.05)
        raise AssertionError(f"timed out waiting for {what}; last status {self.status}")

    def __enter__(self) -> Self:
        self._thread.start()
        self.wait("the learner to start", lambda s: True, timeout_s=60)
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(30)
        assert not self._thread.is_alive()


def episode_of(cid: str, seq: int, steps: int = 30) -> dict[str, Any]:
    return replace(synthetic_episode(seq, steps=steps), collector_id=cid).to_envelope(
        config_hash(load_robot_config(None))
    )


def malformed(link: LearnerJobStatus) -> int:
    return int(link.link["malformed"])


# -- item 5: one message killed the learner --------------------------------------------------------------------


def test_the_messages_that_killed_the_learner_are_counted_and_dropped(tmp_path: Path) -> None:
    ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
    with LearnerThread(tmp_path) as learner:
        poses = PosePublisher(learner.eps.poses)
        # a pose without t, on the port that needs no handshake
        learner.wait("the pose without t", lambda s: malformed(s) >= 1,
                     tick=lambda: poses.publish({"pos": np.zeros(3), "tracked": True}))  # fmt: skip
        dealer = raw_dealer(ctx, learner.eps.episodes, b"robot-1")
        dealer.send(hello("robot-1", learner.cfg_hash))
        assert dealer.poll(10_000) and b"welcome" in dealer.recv()
        bad = [{"stats": {"x": None}}, {"mocap_t": 5}, {"t": {"a": 1}}, {"action": np.full((30, 8), 1e30)}]
        for seq, fields in enumerate(bad):
            dealer.send(pack({**episode_of("robot-1", seq), **fields}))
        before = malformed(learner.wait("the bad episodes", lambda s: malformed(s) >= 1 + len(bad)))
        for seq in range(len(bad)):  # each one answered with its refusal (issue 25.11d)
            assert dealer.poll(10_000)
            refusal = unpack(dealer.recv())
            assert (refusal["kind"], refusal["seq"]) == ("refused", seq)
        dealer.send(pack(episode_of("robot-1", 10)))  # and the learner still serves
        assert dealer.poll(10_000)
        reply = dealer.recv()
        assert b"ack" in reply
        status = learner.wait("a good pose", lambda s: s.link["poses"] >= 1,
                              tick=lambda: poses.publish({"t": 100.0, "pos": np.zeros(3), "tracked": True}))  # fmt: skip
        assert status.episodes == 1 and malformed(status) >= before and status.link["handler_errors"] == 0
        poses.close()
        dealer.close()
    ctx.term()
    assert sorted(Inbox(learner.run.replay)._seen) == [("robot-1", 10)]


def test_garbage_on_all_three_ports_over_real_sockets(tmp_path: Path) -> None:
    """The smoke half of the fuzz test: bytes that are not even ZMTP, and random payloads, on every port."""
    rng = random.Random(14)
    ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
    with LearnerThread(tmp_path) as learner:
        for endpoint in learner.eps.all():
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as raw:
                raw.connect(endpoint.removeprefix("ipc://"))
                raw.sendall(rng.randbytes(4096))
        push = ctx.socket(zmq.PUSH)
        push.linger = 0
        push.connect(learner.eps.poses)
        dealer = raw_dealer(ctx, learner.eps.episodes, b"noise")
        sub = ctx.socket(zmq.SUB)
        sub.connect(learner.eps.weights)
        sub.subscribe(rng.randbytes(64))
        dealer.send(hello("noise", learner.cfg_hash))
        for _ in range(200):
            push.send(rng.randbytes(rng.randrange(0, 300)))
            dealer.send_multipart([rng.randbytes(rng.randrange(0, 300)) for _ in range(rng.randrange(1, 3))])
        with CollectorClient(learner.eps, "robot-1", learner.cfg_hash, Spool(tmp_path / "spool")) as client:
            for seq in range(3):
                client.send_episode(seq, episode_of("robot-1", seq))
            status = learner.wait(
                "the good episodes", lambda s: s.episodes == 3, tick=lambda: client.service(0.02)
            )
            learner.wait("their acks", lambda s: len(client.spool) == 0, tick=lambda: client.service(0.02))
        assert malformed(status) > 0 and status.link["handler_errors"] == 0
        for sock in (push, dealer, sub):
            sock.close(0)
    ctx.term()


def test_a_malformed_episode_is_refused_with_its_reason_and_the_collector_raises_it(tmp_path: Path) -> None:
    """Issue 25.11d: a malformed episode was dropped without an answer, so the collector that sent it re-sent
    it forever, waiting without a reason. `learn` now refuses it saying what was wrong, the collector raises
    that refusal, and the same connection's next good episode is still stored."""
    with LearnerThread(tmp_path) as learner:
        spool = Spool(tmp_path / "spool")
        with CollectorClient(learner.eps, "robot-1", learner.cfg_hash, spool, resend_s=0.2) as client:
            broken = episode_of("robot-1", 0)
            broken["action"] = np.zeros((30, 5))  # a collector bug: 5 actions per step, not 8
            client.send_episode(0, broken)
            with pytest.raises(
                LinkRefusedError, match=r"episode seq 0 refused as malformed: .*action"
            ) as err:
                learner.wait("the refusal", lambda s: False, tick=lambda: client.service(0.02))
            assert "robot-1" in str(err.value)
            status = learner.wait("the count", lambda s: s.link["refused_messages"] >= 1)
            assert status.episodes == 0 and status.link["handler_errors"] == 0
            spool.ack(0)  # the operator fixed the collector and dropped the broken episode
            client.send_episode(1, episode_of("robot-1", 1))
            learner.wait("the good episode", lambda s: s.episodes == 1, tick=lambda: client.service(0.02))
    assert sorted(Inbox(learner.run.replay)._seen) == [("robot-1", 1)]


# -- item 14: a full disk ---------------------------------------------------------------------------------------


def test_a_full_disk_stops_the_acks_not_the_learner(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """The durable write is made to fail as a full disk does (ENOSPC): that cannot be run here for real."""
    real_write = spool_module.write_atomic
    disk = {"full": True}
    replay = tmp_path / "run" / "replay"

    def write_atomic(path: Path, payload: bytes) -> None:
        if disk["full"] and replay in path.parents:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        real_write(path, payload)

    monkeypatch.setattr(spool_module, "write_atomic", write_atomic)
    with (
        caplog.at_level(logging.WARNING, logger="minitaur_hil.system.learner_job"),
        LearnerThread(tmp_path) as learner,
        CollectorClient(
            learner.eps, "robot-1", learner.cfg_hash, Spool(tmp_path / "spool"), resend_s=0.2
        ) as client,
    ):
        client.send_episode(0, episode_of("robot-1", 0))
        status = learner.wait("two failed stores (the send and a re-send)", lambda s: s.storage_failures >= 2,
                              tick=lambda: client.service(0.02))  # fmt: skip
        assert not status.storage_ok and status.episodes == 0
        assert client.spool.pending() == [0]  # not acknowledged: still the collector's
        said = [r.getMessage() for r in caplog.records if "cannot write" in r.getMessage()]
        assert (
            len(said) == 1 and "No space left on device" in said[0] and "acknowledges no episode" in said[0]
        )
        assert not list(replay.glob("*"))  # nothing half-stored

        disk["full"] = False  # space returns
        status = learner.wait("the ack once space returned", lambda s: len(client.spool) == 0,
                              tick=lambda: client.service(0.02))  # fmt: skip
        status = learner.wait("the learner to say so", lambda s: s.storage_ok and s.episodes == 1)
    assert any("writing again" in r.getMessage() for r in caplog.records)
    assert sorted(Inbox(replay)._seen) == [("robot-1", 0)]


# -- item 15: a stop before an episode's first step ----------------------------------------------------------

ROBOT_TOML = """
name = "stop-in-reset"
mode = "emulator"
[episode]
max_steps = 20
[gains]
stand_ramp_s = 0.2
[safestop]
damping_s = 0.1
"""
TRAIN_TOML = """
torch_threads = 1
[sac]
hidden_sizes = [32, 32]
batch_size = 16
learning_starts = 1000
replay_capacity = 10000
"""


def test_a_stop_during_the_reset_is_a_clean_operator_stop(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """SIGTERM (a scheduler's time limit) between episodes: exit 3, one line, nothing stored, resumable."""
    from minitaur_hil.control.operator_flow import OperatorFlow

    robot, train, run = tmp_path / "robot.toml", tmp_path / "train.toml", tmp_path / "run"
    robot.write_text(ROBOT_TOML)
    train.write_text(TRAIN_TOML)
    args = ["train", "--robot", str(robot), "--config", str(train), "--run-dir", str(run)]
    reset = OperatorFlow.reset_before_episode
    resets: list[int] = []

    def reset_then_sigterm(self: OperatorFlow) -> None:
        reset(self)
        resets.append(1)
        if len(resets) == 2:
            os.kill(os.getpid(), signal.SIGTERM)  # lands in the operator's handler, before the next stand-up

    monkeypatch.setattr(OperatorFlow, "reset_before_episode", reset_then_sigterm)
    runner = CliRunner()
    stopped = runner.invoke(app, [*args, "--steps", "1000"])
    assert stopped.exit_code == 3, stopped.output
    assert stopped.exception is None or isinstance(stopped.exception, SystemExit), stopped.exception
    out = " ".join(stopped.output.split())
    assert "episode 1 ended before its first step" in out and "nothing stored" in out
    assert "stopped by the operator: 1 episodes" in out
    assert len(Inbox(run / "replay")) == 1
    monkeypatch.undo()
    resumed = runner.invoke(app, [*args, "--steps", "21", "--resume"])
    assert resumed.exit_code == 0, resumed.output
    assert [int(r["episode"]) for r in read_csv(run / "metrics.csv")] == [0, 1]
    assert len(Inbox(run / "replay")) == 2


# -- the fuzz test ----------------------------------------------------------------------------------------------

ARRAY_FIELDS = ("t", "policy_input", "observation", "action", "mocap_t", "mocap_pos", "mocap_tracked")
_dtypes = st.sampled_from(sorted(ALLOWED_DTYPES)).map(np.dtype)
_arrays = hnp.arrays(_dtypes, hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=6))
_plain = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=12)
    | st.binary(max_size=12),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=8,
)
_values = _plain | _arrays
_bad_numbers = st.sampled_from([np.nan, np.inf, -np.inf, 1e30, -1e30, 1.5, 3e38])


@st.composite
def mutated_episode(draw: st.DrawFn) -> bytes:
    env = episode_of("fuzz", draw(st.integers(0, 2**40)), steps=draw(st.integers(1, 12)))
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["set", "del", "add", "poison", "rows"]))
        key = draw(st.sampled_from(sorted(env)))
        if op == "set":
            env[key] = draw(_values)
        elif op == "del":
            env.pop(key, None)
        elif op == "add":
            env[draw(st.text(max_size=8))] = draw(_values)
        else:
            name = draw(st.sampled_from(ARRAY_FIELDS))
            arr = env.get(name)
            if not isinstance(arr, np.ndarray) or not arr.size:
                continue
            arr = arr.astype(np.float64) if name != "mocap_tracked" else arr.copy()
            if op == "poison":
                arr.flat[draw(st.integers(0, arr.size - 1))] = draw(_bad_numbers)
            else:
                arr = arr[: draw(st.integers(0, len(arr)))]
            env[name] = arr
    payload = pack(env)
    if draw(st.booleans()):  # and sometimes a byte-level accident on top
        cut = draw(st.integers(0, len(payload)))
        payload = payload[:cut] + draw(st.binary(max_size=4)) + payload[cut + 1 :]
    return payload


@st.composite
def mutated_pose(draw: st.DrawFn) -> bytes:
    pose: dict[str, Any] = {"v": PROTOCOL_VERSION, "kind": "pose", "body_key": draw(st.text(max_size=6)),
                            "t": draw(st.floats(0, 1e4)), "pos": np.zeros(3), "tracked": draw(st.booleans())}  # fmt: skip
    for _ in range(draw(st.integers(0, 2))):
        key = draw(st.sampled_from(sorted(pose)))
        if draw(st.booleans()):
            pose[key] = draw(_values)
        else:
            pose.pop(key)
    return pack(pose)


_messages = st.lists(
    st.tuples(st.just("episode"), mutated_episode())
    | st.tuples(st.just("pose"), mutated_pose())
    | st.tuples(st.sampled_from(["episode", "pose"]), st.binary(max_size=64)),
    min_size=1,
    max_size=4,
)


@pytest.fixture
def learner_link(tmp_path: Path) -> Iterator[tuple[LearnerServer, LearnerIntake]]:
    learner = make_learner(tmp_path / "run")
    intake = LearnerIntake(learner, PoseStores(tmp_path / "run" / "mocap"))
    server = LearnerServer(ipc_endpoints(tmp_path), config_hash(learner.robot), intake.on_episode,
                           on_pose=intake.on_pose, max_message_bytes=learner.limits.max_message_bytes)  # fmt: skip
    yield server, intake
    server.close()
    intake.poses.close()
    learner.close()


def test_fuzzed_messages_never_stop_the_learner_nor_cost_a_valid_episode(
    learner_link: tuple[LearnerServer, LearnerIntake],
) -> None:
    server, intake = learner_link
    learner = intake.learner
    cfg_hash = config_hash(learner.robot)
    for cid in ("good", "fuzz"):
        server.handle_router_message(cid.encode(), hello(cid, cfg_hash))
    valid_sent: list[int] = []

    @settings(max_examples=60, deadline=2000, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
    @given(_messages)
    def run(messages: list[tuple[str, bytes]]) -> None:
        for port, payload in messages:
            if port == "pose":
                server.handle_pose_message(payload)
            else:
                server.handle_router_message(b"fuzz", payload)
        seq = len(valid_sent)  # a valid episode alongside every batch
        server.handle_router_message(b"good", pack(episode_of("good", seq, steps=5)))
        valid_sent.append(seq)

    run()
    assert server.stats.handler_errors == 0  # every bad message was recognised as one, none crashed a handler
    assert server.stats.malformed > 0
    assert all(("good", seq) in learner.inbox for seq in valid_sent)  # none of the valid ones lost
    for position in range(len(learner.inbox)):  # and only valid ones stored
        learner.parse(learner.inbox.read(position))
    assert learner.unusable_episodes == 0
    assert learner.counters["episodes"] == len(learner.inbox)
