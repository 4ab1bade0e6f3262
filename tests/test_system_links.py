"""ZeroMQ links: handshake, config-hash refusal, spooling while the learner is away, dedup, CURVE."""

from __future__ import annotations

import json
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zmq

from minitaur_hil.system.episode import Episode
from minitaur_hil.system.keys import (
    CurveKeyError,
    CurveKeys,
    EndpointError,
    allow_client,
    generate_keypair,
    is_loopback_endpoint,
    load_keypair,
    load_public_key,
)
from minitaur_hil.system.spool import Inbox, Spool
from minitaur_hil.system.wire import pack, unpack
from minitaur_hil.system.zmq_clients import CollectorClient, PosePublisher
from minitaur_hil.system.zmq_link import (
    MAX_POSE_BYTES,
    LearnerEndpoints,
    LearnerServer,
    LinkRefusedError,
)
from tests.helpers import free_port_base, hello, ipc_endpoints, make_episode, raw_dealer, wait_until


class Store:
    def __init__(self, path: Path) -> None:
        self.inbox = Inbox(path)

    def __call__(self, collector_id: str, seq: int, env: dict[str, Any]) -> bool:
        self.inbox.accept(collector_id, seq, env)
        return True


def pump(server: LearnerServer, client: CollectorClient, until: Any, timeout_s: float = 5.0) -> None:
    """Service both ends until ``until()`` holds."""
    wait_until(
        until, timeout_s, tick=lambda: (server.poll(0.02), client.service(timeout_s=0.02)), interval_s=0
    )


def subscribed(server: LearnerServer, client: CollectorClient) -> bool:
    """Publish a probe (version -1) and say whether the client got weights: a PUB drops what it sends before a
    SUB has joined, so call it until it is true (a probe still in flight then arrives before later weights)."""
    server.publish_weights(
        {"kind": "weights", "cfg_hash": client.cfg_hash, "policy_version": -1, "w": np.ones(1)}
    )
    return client.poll_weights() is not None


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
        wait_until(lambda: subscribed(server, client), what="the SUB to join")
        for version in range(20):
            server.publish_weights(
                {"kind": "weights", "cfg_hash": "h", "policy_version": version, "w": np.ones(3)}
            )
        seen: list[int] = []

        def newest() -> bool:
            latest = client.poll_weights()
            if latest is not None:
                seen.append(latest["policy_version"])
            return bool(seen) and seen[-1] == 19

        wait_until(newest, what="version 19")
        # each poll gave the newest that had arrived (versions only go up), and 19 was the last
        assert seen == sorted(seen) and len(set(seen)) == len(seen)
        assert client.poll_weights() is None


def test_poses_reach_learner(tmp_path: Path) -> None:
    eps = ipc_endpoints(tmp_path)
    poses: list[dict[str, Any]] = []
    with LearnerServer(eps, "h", Store(tmp_path / "i"), on_pose=poses.append) as server:
        pub = PosePublisher(eps.poses)

        def connected() -> bool:  # a PUSH drops what it sends before it is connected: probe until one lands
            pub.publish({"t": -1.0, "pos": np.zeros(3), "tracked": False})
            server.poll(0.02)
            return bool(poses)

        wait_until(connected, what="the pose link to connect")
        for i in range(5):
            pub.publish({"t": 0.01 * i, "pos": np.array([i, 0.0, 0.2]), "tracked": True})
        wait_until(lambda: len([p for p in poses if p["t"] >= 0]) == 5, tick=lambda: server.poll(0.02))
        pub.close()
    assert [p["t"] for p in poses if p["t"] >= 0] == pytest.approx([0.0, 0.01, 0.02, 0.03, 0.04])
    assert poses[-5]["t"] == 0.0  # every probe came before the real poses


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
            wait_until(
                lambda: server.stats.auth_failures >= 1,
                what="the intruder's handshake to fail",
                tick=lambda: (server.poll(0.02), bad.service(0.02)),
            )
            assert not bad.connected and len(store.inbox) == 0
            with CollectorClient(
                eps, "robot", "h", Spool(tmp_path / "s2"), keys=client_keys(robot_secret)
            ) as good:
                good.send_episode(0, replace(make_episode(), collector_id="robot").to_envelope("h"))
                pump(server, good, lambda: len(good.spool) == 0)
                # weights that reach the allowed robot, published after the intruder could have subscribed
                wait_until(lambda: subscribed(server, good), what="the allowed robot's weights")
            assert bad.poll_weights() is None  # no key, no weights either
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


# -- issue 14: ids bound to connections, bounded messages, strict endpoints, key files --------------------------


def await_reply(server: LearnerServer, sock: zmq.Socket[bytes], timeout_s: float = 5.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        server.poll(0.02)
        if sock.poll(0):
            return unpack(sock.recv())
    raise AssertionError("no reply in time")


def test_a_peer_cannot_store_under_another_collectors_id(tmp_path: Path) -> None:
    """A peer named "other" stored robot-1's seq 3, and robot-1's own episode 3 was then dropped as a duplicate."""
    eps = ipc_endpoints(tmp_path)
    store = Store(tmp_path / "inbox")
    ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
    with LearnerServer(eps, "h", store) as server:
        other = raw_dealer(ctx, eps.episodes, b"other")
        other.send(hello("other"))
        assert await_reply(server, other)["kind"] == "welcome"
        forged = make_episode(seq=3, steps=4)  # collector_id "robot-1"
        other.send(pack(forged.to_envelope("h")))
        wait_until(lambda: server.stats.spoofed >= 1, what="the forgery", tick=lambda: server.poll(0.02))
        assert server.stats.spoofed == 1 and len(store.inbox) == 0
        liar = raw_dealer(ctx, eps.episodes, b"liar")  # a hello naming another id than its connection's
        liar.send(hello("robot-1"))
        assert await_reply(server, liar)["kind"] == "refused"
        other.close()
        liar.close()
        with CollectorClient(eps, "robot-1", "h", Spool(tmp_path / "spool")) as real:
            real.send_episode(3, make_episode(seq=3).to_envelope("h"))
            pump(server, real, lambda: len(real.spool) == 0)
    ctx.term()
    assert ("robot-1", 3) in store.inbox
    stored = Episode.from_envelope(store.inbox.read(0))
    assert stored.steps == 5  # robot-1's own episode, not the forgery


def test_curve_binds_a_collector_id_to_its_key(tmp_path: Path) -> None:
    """With CURVE, another allowed key (here the mocap host's) cannot take a robot's id, even after a restart."""
    keys = tmp_path / "keys"
    _, learner_secret = generate_keypair(keys, "learner")
    for name in ("robot-1", "mocap"):
        allow_client(tmp_path / "allowed", generate_keypair(keys, name)[0])
    lpub, lsec = load_keypair(learner_secret)
    server_keys = CurveKeys(public=lpub, secret=lsec, allow_dir=tmp_path / "allowed")

    def client_keys(name: str) -> CurveKeys:
        pub, sec = load_keypair(keys / f"{name}.key_secret")
        return CurveKeys(public=pub, secret=sec, server_public=lpub)

    store = Store(tmp_path / "inbox")
    bindings = tmp_path / "collector_keys.json"
    for restart in range(2):
        eps = LearnerEndpoints.on_host("127.0.0.1", free_port_base())
        with LearnerServer(eps, "h", store, keys=server_keys, bindings_file=bindings) as server:
            if restart == 0:
                with CollectorClient(
                    eps, "robot-1", "h", Spool(tmp_path / "s1"), keys=client_keys("robot-1")
                ) as real:
                    real.send_episode(0, make_episode(seq=0).to_envelope("h"))
                    pump(server, real, lambda: len(real.spool) == 0)
            with CollectorClient(
                eps, "robot-1", "h", Spool(tmp_path / f"s-{restart}"), keys=client_keys("mocap")
            ) as impostor:
                impostor.send_episode(1, make_episode(seq=1).to_envelope("h"))
                with pytest.raises(LinkRefusedError, match="belongs to another CURVE key"):
                    pump(server, impostor, lambda: False)
            assert server.stats.spoofed == 1
    assert sorted(store.inbox._seen) == [("robot-1", 0)]
    assert json.loads(bindings.read_text())["robot-1"] == load_public_key(keys / "robot-1.key").decode()
    bindings.write_text("{not json")
    with pytest.raises(ValueError, match=r"collector_keys\.json is damaged"):
        LearnerServer(LearnerEndpoints.on_host("127.0.0.1", free_port_base()), "h", store, keys=server_keys,
                      bindings_file=bindings)  # fmt: skip


def test_oversized_messages_are_cut_off_before_they_are_read(tmp_path: Path) -> None:
    """zmq.MAXMSGSIZE: the peer of a message beyond the bound is disconnected; the message is never handled."""
    eps = ipc_endpoints(tmp_path)
    episodes: list[int] = []
    poses: list[dict[str, Any]] = []

    def on_episode(cid: str, seq: int, env: dict[str, Any]) -> bool:
        episodes.append(seq)
        return True

    def publish_until_received(pub: PosePublisher, server: LearnerServer) -> None:
        seen = len(poses)
        wait_until(
            lambda: len(poses) > seen,
            what="a pose to come through",
            tick=lambda: (pub.publish({"t": 2.0, "pos": np.zeros(3), "tracked": True}), server.poll(0.05)),
        )

    ctx: zmq.Context[zmq.Socket[bytes]] = zmq.Context()
    with LearnerServer(eps, "h", on_episode, on_pose=poses.append, max_message_bytes=200_000) as server:
        pub = PosePublisher(eps.poses)
        publish_until_received(pub, server)  # connected
        sent = pub.sent
        pub.publish({"t": 1.0, "pos": np.zeros(3), "tracked": True, "pad": b"x" * (MAX_POSE_BYTES + 1)})
        assert pub.sent == sent + 1
        publish_until_received(pub, server)  # the link comes back for the small ones
        pub.close()
        assert all("pad" not in p for p in poses)

        big = raw_dealer(ctx, eps.episodes, b"robot-1")
        monitor = big.get_monitor_socket(zmq.EVENT_DISCONNECTED)
        big.send(hello("robot-1"))
        assert await_reply(server, big)["kind"] == "welcome"
        huge = make_episode(seq=1, steps=400).to_envelope("h")  # ~ 220 kB
        assert len(pack(huge)) > 200_000
        big.send(pack(huge))
        wait_until(
            lambda: monitor.poll(0),
            what="the learner to drop the connection of an oversized message",
            tick=lambda: server.poll(0.02),
        )
        big.disable_monitor()
        monitor.close()
        big.close()
        with CollectorClient(eps, "robot-1", "h", Spool(tmp_path / "spool")) as client:
            client.send_episode(5, make_episode(seq=5).to_envelope("h"))
            pump(server, client, lambda: len(client.spool) == 0)
    ctx.term()
    assert episodes == [5]


def test_a_learner_host_is_an_address_or_a_name_not_an_endpoint_fragment(tmp_path: Path) -> None:
    """`--learner '127.0.0.1:1;0.0.0.0'` passed the loopback check and bound every port on 0.0.0.0 without keys."""
    assert not is_loopback_endpoint("tcp://127.0.0.1:1;0.0.0.0:57555")
    assert not is_loopback_endpoint("tcp://127.0.0.1:5555/x") and not is_loopback_endpoint("tcp://*:5555")
    assert is_loopback_endpoint("tcp://[::1]:5555") and is_loopback_endpoint("tcp://localhost:5555")
    for host in ("127.0.0.1:1;0.0.0.0", "127.0.0.1:1", "tcp://127.0.0.1", "a b", "-x", "", "a..b"):
        with pytest.raises(EndpointError):
            LearnerEndpoints.on_host(host, 57555)
    with pytest.raises(EndpointError):
        LearnerEndpoints.on_host("127.0.0.1", 65534)
    assert LearnerEndpoints.on_host("::1", 5555).poses == "tcp://[::1]:5557"
    assert LearnerEndpoints.on_host("workstation.lab", 5555).episodes == "tcp://workstation.lab:5555"
    with pytest.raises(CurveKeyError, match="CURVE keys are required"):
        LearnerServer(LearnerEndpoints("tcp://127.0.0.1:1;0.0.0.0:57555"), "h", Store(tmp_path / "i"))


def test_secret_keys_are_created_private_and_never_allowed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def no_chmod(*args: object, **kwargs: object) -> None:
        raise AssertionError("a secret key must be created 0600, not chmod'ed after it was written")

    monkeypatch.setattr(os, "chmod", no_chmod)
    monkeypatch.setattr(Path, "chmod", no_chmod)
    old = os.umask(0)  # the most permissive umask: nothing but the mode given at creation protects it
    try:
        public, secret = generate_keypair(tmp_path / "keys", "robot-1")
    finally:
        os.umask(old)
    monkeypatch.undo()
    assert (secret.stat().st_mode & 0o777) == 0o600
    assert load_keypair(secret)[0] == load_public_key(public)  # zmq.auth reads what was written
    with pytest.raises(CurveKeyError, match="holds a secret key"):
        allow_client(tmp_path / "allowed", secret)
    assert not (tmp_path / "allowed").exists() or not list((tmp_path / "allowed").iterdir())
    target = allow_client(tmp_path / "allowed", public)
    assert target.name == "robot-1.key" and load_public_key(target) == load_public_key(public)
