"""ZeroMQ links: handshake, config-hash refusal, spooling while the learner is away, dedup, CURVE."""

from __future__ import annotations

import socket
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from minitaur_hil.system.keys import (
    CurveKeyError,
    CurveKeys,
    allow_client,
    generate_keypair,
    is_loopback_endpoint,
    load_keypair,
    load_public_key,
)
from minitaur_hil.system.spool import Inbox, Spool
from minitaur_hil.system.zmq_link import (
    CollectorClient,
    LearnerEndpoints,
    LearnerServer,
    LinkRefusedError,
    PosePublisher,
)
from tests.test_system_wire import make_episode


def free_port_base() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
    return port if port < 65000 else 40000


def ipc_endpoints(tmp_path: Path) -> LearnerEndpoints:
    return LearnerEndpoints(f"ipc://{tmp_path}/ep", f"ipc://{tmp_path}/w", f"ipc://{tmp_path}/p")


class Store:
    def __init__(self, path: Path) -> None:
        self.inbox = Inbox(path)

    def __call__(self, collector_id: str, seq: int, env: dict[str, Any]) -> bool:
        self.inbox.accept(collector_id, seq, env)
        return True


def pump(server: LearnerServer, client: CollectorClient, until: Any, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        server.poll(0.02)
        client.service(timeout_s=0.02)
        if until():
            return
    raise AssertionError("condition not reached in time")


def test_episodes_delivered_once_and_acked(tmp_path: Path) -> None:
    eps = ipc_endpoints(tmp_path)
    store = Store(tmp_path / "inbox")
    with (
        LearnerServer(eps, "h1", store) as server,
        CollectorClient(eps, "robot-1", "h1", Spool(tmp_path / "spool")) as client,
    ):
        for seq in range(3):
            client.send_episode(seq, make_episode(seq=seq).to_envelope("h1"))
        pump(server, client, lambda: len(client.spool) == 0)
        assert len(store.inbox) == 3
        # a re-send of an already stored episode is acked but not stored twice
        client.spool.put(1, make_episode(seq=1).to_envelope("h1"))
        pump(server, client, lambda: len(client.spool) == 0)
        assert len(store.inbox) == 3
        assert client.connected


def test_collector_spools_while_learner_is_away(tmp_path: Path) -> None:
    eps = ipc_endpoints(tmp_path)
    spool = Spool(tmp_path / "spool")
    with CollectorClient(eps, "robot-1", "h1", spool, resend_s=0.2) as client:
        t0 = time.monotonic()
        for seq in range(4):
            client.send_episode(seq, make_episode(seq=seq).to_envelope("h1"))
        assert time.monotonic() - t0 < 1.0  # never waits on the absent learner
        assert spool.pending() == [0, 1, 2, 3]
        store = Store(tmp_path / "inbox")
        with LearnerServer(eps, "h1", store) as server:
            pump(server, client, lambda: len(spool) == 0)
        assert sorted(seq for _, seq in store.inbox._seen) == [0, 1, 2, 3]


def test_config_hash_mismatch_refused_with_both_hashes(tmp_path: Path) -> None:
    eps = ipc_endpoints(tmp_path)
    store = Store(tmp_path / "inbox")
    with (
        LearnerServer(eps, "learner-hash", store) as server,
        CollectorClient(eps, "robot-9", "robot-hash", Spool(tmp_path / "spool")) as client,
    ):
        client.send_episode(0, make_episode().to_envelope("robot-hash"))
        with pytest.raises(LinkRefusedError) as err:
            pump(server, client, lambda: False)
        assert "learner-hash" in str(err.value) and "robot-hash" in str(err.value)
        assert server.stats.refused_peers >= 1
        assert len(store.inbox) == 0


def test_weights_latest_only(tmp_path: Path) -> None:
    eps = ipc_endpoints(tmp_path)
    with (
        LearnerServer(eps, "h", Store(tmp_path / "i")) as server,
        CollectorClient(eps, "r", "h", Spool(tmp_path / "s")) as client,
    ):
        pump(server, client, lambda: client.connected)
        time.sleep(0.2)  # let the SUB finish subscribing
        for version in range(20):
            server.publish_weights(
                {"kind": "weights", "cfg_hash": "h", "policy_version": version, "w": np.ones(3)}
            )
        time.sleep(0.2)
        latest = client.poll_weights()
        assert latest is not None and latest["policy_version"] == 19
        assert client.poll_weights() is None


def test_poses_reach_learner(tmp_path: Path) -> None:
    eps = ipc_endpoints(tmp_path)
    poses: list[dict[str, Any]] = []
    with LearnerServer(eps, "h", Store(tmp_path / "i"), on_pose=poses.append) as server:
        pub = PosePublisher(eps.poses)
        time.sleep(0.3)
        for i in range(5):
            pub.publish({"t": 0.01 * i, "pos": np.array([i, 0.0, 0.2]), "tracked": True})
        deadline = time.monotonic() + 3
        while len(poses) < 5 and time.monotonic() < deadline:
            server.poll(0.05)
        pub.close()
    assert [p["t"] for p in poses] == pytest.approx([0.0, 0.01, 0.02, 0.03, 0.04])


def test_curve_required_off_loopback(tmp_path: Path) -> None:
    assert is_loopback_endpoint("tcp://127.0.0.1:5555") and is_loopback_endpoint("ipc:///tmp/x")
    assert not is_loopback_endpoint("tcp://10.0.0.5:5555")
    with pytest.raises(CurveKeyError, match="CURVE keys are required"):
        CollectorClient(LearnerEndpoints.on_host("10.0.0.5"), "r", "h", Spool(tmp_path / "s"))


def test_curve_peer_without_allowed_key_gets_nothing(tmp_path: Path) -> None:
    keys = tmp_path / "keys"
    _, learner_secret = generate_keypair(keys, "learner")
    robot_public, robot_secret = generate_keypair(keys, "robot")
    _, intruder_secret = generate_keypair(keys, "intruder")
    allow_client(tmp_path / "allowed", robot_public)
    assert (robot_secret.stat().st_mode & 0o777) == 0o600
    with pytest.raises(CurveKeyError, match="refusing to overwrite"):
        generate_keypair(keys, "robot")
    lpub, lsec = load_keypair(learner_secret)
    server_keys = CurveKeys(public=lpub, secret=lsec, allow_dir=tmp_path / "allowed")
    eps = LearnerEndpoints.on_host("127.0.0.1", free_port_base())
    store = Store(tmp_path / "inbox")

    def client_keys(secret: Path) -> CurveKeys:
        pub, sec = load_keypair(secret)
        return CurveKeys(public=pub, secret=sec, server_public=load_public_key(keys / "learner.key"))

    with LearnerServer(eps, "h", store, keys=server_keys) as server:
        with CollectorClient(
            eps, "intruder", "h", Spool(tmp_path / "s1"), keys=client_keys(intruder_secret)
        ) as bad:
            bad.send_episode(0, make_episode().to_envelope("h"))
            deadline = time.monotonic() + 2
            while time.monotonic() < deadline:
                server.poll(0.05)
                bad.service(0.02)
            assert not bad.connected and len(store.inbox) == 0
            assert server.stats.auth_failures >= 1
            server.publish_weights({"kind": "weights", "cfg_hash": "h", "policy_version": 1, "w": np.ones(2)})
            time.sleep(0.3)
            assert bad.poll_weights() is None  # no key, no weights either
        with CollectorClient(
            eps, "robot", "h", Spool(tmp_path / "s2"), keys=client_keys(robot_secret)
        ) as good:
            good.send_episode(0, make_episode().to_envelope("h"))
            pump(server, good, lambda: len(good.spool) == 0)
        assert len(store.inbox) == 1


def test_restarted_collector_takes_over_a_half_open_id(tmp_path: Path) -> None:
    """A robot that lost power never closed its connection: the restarted process must still get through."""
    eps = ipc_endpoints(tmp_path)
    store = Store(tmp_path / "inbox")
    with LearnerServer(eps, "h", store) as server:
        old = CollectorClient(eps, "robot-1", "h", Spool(tmp_path / "old"))
        pump(server, old, lambda: old.connected)  # connected, then never heard from again (not closed)
        with CollectorClient(eps, "robot-1", "h", Spool(tmp_path / "new")) as new:
            new.send_episode(0, make_episode().to_envelope("h"))
            pump(server, new, lambda: len(new.spool) == 0)
        assert server.stats.takeovers == 1
        old.close()
    assert len(store.inbox) == 1
