"""The mocap job streams real NatNet poses (from the NatNet server on loopback) to the learner's pose link."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from minitaur_hil.mocap.natnet_server import NatNetServer
from minitaur_hil.mocap.sample import RigidBodyPose
from minitaur_hil.system.learner_job import fill_mocap_from_stream
from minitaur_hil.system.mocap_job import stream_mocap
from minitaur_hil.system.pose_store import PoseStore, PoseStores
from minitaur_hil.system.zmq_link import LearnerEndpoints, LearnerServer


def test_poses_stream_from_natnet_to_learner(tmp_path: Path) -> None:
    eps = LearnerEndpoints(f"ipc://{tmp_path}/e", f"ipc://{tmp_path}/w", f"ipc://{tmp_path}/p")
    stores = PoseStores(tmp_path / "mocap")
    received: list[dict[str, Any]] = []

    def on_pose(p: dict[str, Any]) -> None:
        received.append(p)
        stores.add(p)

    x = {"value": 0.0}

    def provider() -> list[RigidBodyPose]:
        x["value"] += 0.01
        return [RigidBodyPose(1, "minitaur", (x["value"], 0.0, 0.2), (0.0, 0.0, 0.0, 1.0))]

    stop = threading.Event()
    with (
        NatNetServer(rate_hz=120.0, pose_provider=provider) as server,
        LearnerServer(eps, "h", lambda *a: True, on_pose=on_pose) as learner,
    ):
        job = threading.Thread(
            target=stream_mocap, args=(server.url, "minitaur", eps.poses), kwargs={"stop": stop}, daemon=True
        )
        job.start()
        deadline = time.monotonic() + 10
        while len(received) < 30 and time.monotonic() < deadline:
            learner.poll(0.05)
        stop.set()
        job.join(5)
    assert len(received) >= 30
    t = np.array([p["t"] for p in received])
    xs = np.array([p["pos"][0] for p in received])
    assert np.all(np.diff(t) > 0) and np.all(np.diff(xs) > 0)  # Z-up x advances as the server moved it
    assert abs(t[-1] - time.time()) < 5.0  # on the common (wall) clock
    envelope: dict[str, Any] = {"t": t[5:15].copy(), "mocap_t": np.zeros(0), "mocap_body": "minitaur"}
    fill_mocap_from_stream(envelope, stores)
    assert len(envelope["mocap_t"]) >= 10 and envelope["mocap_tracked"].all()
    other: dict[str, Any] = {"t": t[5:15].copy(), "mocap_t": np.zeros(0), "mocap_body": "robot-2"}
    fill_mocap_from_stream(other, stores)  # another robot's body: none of these poses are its own
    assert len(other["mocap_t"]) == 0
    stores.close()
    assert len(PoseStore(tmp_path / "mocap" / "poses-minitaur.bin")) == len(received)


def test_pose_store_drops_a_torn_record(tmp_path: Path) -> None:
    store = PoseStore(tmp_path / "p.bin")
    store.add({"t": 1.0, "pos": np.array([1.0, 2.0, 3.0]), "tracked": True})
    store.close()
    with (tmp_path / "p.bin").open("ab") as fh:
        fh.write(b"\x00" * 7)
    again = PoseStore(tmp_path / "p.bin")
    assert len(again) == 1
    assert again.track(0.0, 2.0).pos[0].tolist() == pytest.approx([1.0, 2.0, 3.0])
    again.add({"t": 2.0, "pos": np.array([4.0, 5.0, 6.0]), "tracked": True})  # after the torn tail was cut
    again.close()
    third = PoseStore(tmp_path / "p.bin")
    assert third.track(0.0, 3.0).t.tolist() == [1.0, 2.0]
    assert third.track(1.5, 3.0).pos[0].tolist() == pytest.approx([4.0, 5.0, 6.0])
