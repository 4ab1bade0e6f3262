"""Helpers shared by several test modules (fixtures shared by several modules live in conftest.py). Test
modules import from here, never from each other: ``from tests.helpers import wait_until``.

``tests`` is a package (``tests/__init__.py``), so pytest's default ``prepend`` import mode puts the repository
root on ``sys.path`` and this import works from a clean clone with a plain ``pytest``.
"""

from __future__ import annotations

import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

if TYPE_CHECKING:
    import zmq

    from minitaur_hil.mocap.natnet_faults import NatNetFaults
    from minitaur_hil.system.episode import Episode
    from minitaur_hil.system.learner import Learner
    from minitaur_hil.system.zmq_link import LearnerEndpoints

T = TypeVar("T")


# -- waiting on a condition, never on the clock ----------------------------------------------------------------


def wait_until(
    condition: Callable[[], T],
    timeout_s: float = 5.0,
    *,
    what: str = "the condition",
    tick: Callable[[], object] | None = None,
    interval_s: float = 0.005,
) -> T:
    """Return ``condition()``'s first truthy value, calling ``tick()`` (e.g. a server's poll) before each try
    and sleeping ``interval_s`` between tries; raise ``AssertionError`` naming ``what`` after ``timeout_s``.

    The timeout is a generous bound for a shared CI machine, never the thing under test: a test that needs
    "nothing happens" sends a later message that must arrive and checks the earlier one did not precede it.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        if tick is not None:
            tick()
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(interval_s)


# -- the job links ------------------------------------------------------------------------------------------------


def free_port_base() -> int:
    """A free TCP port on loopback (the learner binds it and the next two)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
    return port if port < 65000 else 40000


def ipc_endpoints(tmp_path: Path) -> LearnerEndpoints:
    from minitaur_hil.system.zmq_link import LearnerEndpoints

    return LearnerEndpoints(f"ipc://{tmp_path}/ep", f"ipc://{tmp_path}/w", f"ipc://{tmp_path}/p")


def raw_dealer(ctx: zmq.Context[zmq.Socket[bytes]], endpoint: str, identity: bytes) -> zmq.Socket[bytes]:
    """A bare DEALER socket to speak the episode link by hand."""
    import zmq

    sock = ctx.socket(zmq.DEALER)
    sock.linger = 0
    sock.identity = identity
    sock.connect(endpoint)
    return sock


def hello(cid: str, cfg_hash: str = "h") -> bytes:
    from minitaur_hil.system.wire import PROTOCOL_VERSION, pack

    return pack({"v": PROTOCOL_VERSION, "kind": "hello", "cfg_hash": cfg_hash, "collector_id": cid})


# -- episodes and a small learner ------------------------------------------------------------------------------

#: A SAC small enough to train in a test.
SMALL_SAC = {"hidden_sizes": [32, 32], "batch_size": 16, "learning_starts": 20, "replay_capacity": 10_000}

#: ``learn --config`` for that SAC.
TRAIN_TOML = """
seed = 1
torch_threads = 1
[sac]
hidden_sizes = [32, 32]
batch_size = 16
learning_starts = 20
replay_capacity = 10000
"""


def make_episode(steps: int = 5, seq: int = 0) -> Episode:
    """An episode of random arrays of the right shapes (collector "robot-1"), for the wire and the links."""
    from minitaur_hil.system.episode import Episode, MocapTrack

    rng = np.random.default_rng(seq)
    t = 0.02 * np.arange(steps + 1)
    return Episode(
        collector_id="robot-1",
        seq=seq,
        index=seq,
        policy_version=3,
        policy_age_s=1.5,
        t=t,
        policy_input=rng.standard_normal((steps + 1, 112)).astype(np.float32),
        observation=rng.standard_normal((steps + 1, 12)).astype(np.float32),
        action=rng.uniform(-1, 1, (steps, 8)).astype(np.float32),
        terminated=False,
        truncated=True,
        end_reason="time_limit",
        mocap=MocapTrack(t=np.arange(0, 0.2, 1 / 120), pos=np.zeros((24, 3)), tracked=np.ones(24, bool)),
        safety_events=[{"reason": "none"}],
        stats={"overruns": 0.0},
    )


def synthetic_episode(
    seq: int, steps: int = 30, speed: float = 0.3, gap: tuple[float, float] | None = None
) -> Episode:
    """An episode of collector "emu" moving forward at ``speed`` m/s under mocap at 120 Hz, with an occlusion
    ``gap`` (seconds after the start) if given: what the learner turns into rewards."""
    from minitaur_hil.system.episode import Episode, MocapTrack

    rng = np.random.default_rng(seq)
    t = 0.02 * np.arange(steps + 1) + 100.0
    mt = np.arange(t[0] - 0.01, t[-1] + 0.02, 1 / 120)
    pos = np.stack([speed * (mt - t[0]), np.zeros_like(mt), np.full_like(mt, 0.2)], axis=1)
    tracked = np.ones(len(mt), bool)
    if gap is not None:
        tracked &= ~((mt > gap[0] + t[0]) & (mt < gap[1] + t[0]))
    return Episode(
        collector_id="emu", seq=seq, index=seq, policy_version=0, policy_age_s=0.0, t=t,
        policy_input=rng.standard_normal((steps + 1, 112)).astype(np.float32),
        observation=(0.1 * rng.standard_normal((steps + 1, 12))).astype(np.float32),
        action=rng.uniform(-1, 1, (steps, 8)).astype(np.float32),
        terminated=seq % 2 == 1, truncated=seq % 2 == 0, end_reason="fall" if seq % 2 else "time_limit",
        mocap=MocapTrack(mt, pos, tracked),
    )  # fmt: skip


def make_learner(root: Path, resume: bool = False) -> Learner:
    """A learner with :data:`SMALL_SAC` on a new (or, with ``resume``, the existing) run at ``root``."""
    from minitaur_hil.config import load_robot_config
    from minitaur_hil.system.config import TrainConfig
    from minitaur_hil.system.learner import Learner
    from minitaur_hil.system.rundir import RunDir

    train = TrainConfig(seed=3, sac=SMALL_SAC, torch_threads=1)
    return Learner(RunDir(root).create(), load_robot_config(None), train, resume=resume)


# -- the hardware path without hardware ----------------------------------------------------------------------


@contextmanager
def loopback_bench(tmp_path: Path, natnet_faults: NatNetFaults | None = None) -> Iterator[Path]:
    """A robot file for the hardware path without hardware (the control and train hardware-path tests): a
    socketcand server on loopback bridging to a real-time light rig (StandRig), a NatNet server streaming a
    fixed pose (with ``natnet_faults``, if given), and a calibration file on disk."""
    from minitaur_hil.can.socketcand import SocketcandServer
    from minitaur_hil.can.stand_rig import RigSettings, StandRig
    from minitaur_hil.mocap.natnet_server import NatNetServer
    from minitaur_hil.mocap.sample import RigidBodyPose
    from minitaur_hil.resources import data_dir

    rig = StandRig(RigSettings(pose=2.0)).start()
    server = SocketcandServer(f"virtual:{rig.channel}").start()
    natnet = NatNetServer(
        rate_hz=100.0,
        pose_provider=lambda: [RigidBodyPose(1, "minitaur", (0.1, 0.0, 0.18), (0, 0, 0, 1))],
        faults=natnet_faults,
    )
    natnet.start()
    calibration = tmp_path / "robot-cal.toml"
    shipped = data_dir("calibration").joinpath("emulated.toml").read_text()
    # A calibration names its robot, and only that robot may use it.
    calibration.write_text(
        shipped.replace('robot = "emulated-minitaur"', 'robot = "loopback-bench"', 1), encoding="utf-8"
    )
    robot = tmp_path / "robot.toml"
    robot.write_text(
        f"""
name = "loopback-bench"
mode = "hardware"
calibration = "robot-cal.toml"
[bus]
spec = "{server.spec}"
reply_timeout_s = 0.05
[mocap]
url = "{natnet.url}"
[rates]
bus_multiple = 4
[gains]
stand_ramp_s = 0.1
[safestop]
damping_s = 0.1
[safety]  # a loaded CI machine is slower than a robot's computer: wide margins, the wiring is under test
can_timeout_cycles = 20
imu_timeout_s = 0.5
mocap_max_age_s = 0.5
overrun_streak = 1000
""",
        encoding="utf-8",
    )
    try:
        yield robot
    finally:
        natnet.close()
        server.close()
        rig.close()


# -- the command line ----------------------------------------------------------------------------------------------


def run_until_the_reader_leaves(args: list[str], timeout_s: float = 60.0) -> tuple[int, bytes, str]:
    """``minitaur-hil ARGS | head -1``: the command's stdout goes into a 4 KiB pipe whose reader takes one line
    and closes it; returns (exit status, that line, stderr). A command printing more than 8 KiB is then
    certain to write into the closed pipe, whatever the scheduling."""
    import fcntl
    import os
    import subprocess
    import sys

    read_end, write_end = os.pipe()
    fcntl.fcntl(read_end, fcntl.F_SETPIPE_SZ, 4096)
    proc = subprocess.Popen(
        [sys.executable, "-m", "minitaur_hil", *args], stdout=write_end, stderr=subprocess.PIPE, text=True
    )
    os.close(write_end)
    with os.fdopen(read_end, "rb") as reader:
        line = reader.readline()
    _, stderr = proc.communicate(timeout=timeout_s)
    return proc.returncode, line, stderr


# -- small runs in the built-in emulator ---------------------------------------------------------------------


def emulated_robot_toml(name: str, max_steps: int) -> str:
    """A robot file for the built-in emulator with short episodes and a quick stand-up and safe stop."""
    return f"""
name = "{name}"
mode = "emulator"
[episode]
max_steps = {max_steps}
[gains]
stand_ramp_s = 0.2
[safestop]
damping_s = 0.1
"""


def small_train_toml(learning_starts: int, hidden: int = 16, batch: int = 16, replay: int = 5000) -> str:
    """A training file with a small learner (one thread) that starts learning after ``learning_starts`` steps."""
    return f"""
torch_threads = 1
[sac]
hidden_sizes = [{hidden}, {hidden}]
batch_size = {batch}
learning_starts = {learning_starts}
replay_capacity = {replay}
"""


# -- the emulator as a process of its own ----------------------------------------------------------------------


def start_emulator_process(
    *args: str, timeout_s: float = 60.0
) -> tuple[subprocess.Popen[str], dict[str, Any]]:
    """``python -m minitaur_hil emulate --json ARGS`` and the addresses it printed; fails the test if none."""
    import json
    import os
    import sys

    import pytest

    proc = subprocess.Popen(
        [sys.executable, "-m", "minitaur_hil", "emulate", *args, "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        if line.startswith("{"):
            return proc, json.loads(line)
    proc.kill()
    pytest.fail(f"the emulator process printed no addresses: {proc.communicate()[1]}")
