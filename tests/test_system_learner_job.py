"""`minitaur-hil learn` as a real process: kill -9 mid-run and a restart lose no episode; training goes on."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from minitaur_hil.config import config_hash, load_robot_config
from minitaur_hil.system.episode import Episode
from minitaur_hil.system.metrics import read_csv
from minitaur_hil.system.spool import Inbox, Spool
from minitaur_hil.system.zmq_clients import CollectorClient
from minitaur_hil.system.zmq_link import LearnerEndpoints
from tests.helpers import TRAIN_TOML, free_port_base, wait_until
from tests.helpers import synthetic_episode as learner_episode


def start_learner(run: Path, cfg: Path, port: int, resume: bool) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "minitaur_hil", "learn", "--run-dir", str(run), "--config", str(cfg),
           "--port", str(port)]  # fmt: skip
    if resume:
        cmd.append("--resume")
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def synthetic_episode(seq: int) -> Episode:
    """This test's collector's episodes (the learner takes a collector's episodes only under its own id)."""
    return replace(learner_episode(seq), collector_id="emu-1")


def wait_acked(client: CollectorClient, timeout_s: float) -> None:
    if not client.flush(timeout_s):
        raise AssertionError(f"{len(client.spool)} episodes still unacknowledged after {timeout_s} s")


@pytest.mark.slow
def test_learner_kill9_and_restart_lose_nothing(tmp_path: Path) -> None:
    cfg = tmp_path / "train.toml"
    cfg.write_text(TRAIN_TOML)
    run = tmp_path / "run"
    port = free_port_base()
    endpoints = LearnerEndpoints.on_host("127.0.0.1", port)
    cfg_hash = config_hash(load_robot_config(None))
    proc = start_learner(run, cfg, port, resume=False)
    client = CollectorClient(endpoints, "emu-1", cfg_hash, Spool(tmp_path / "spool"), resend_s=0.5)
    try:
        for seq in range(3):
            client.send_episode(seq, synthetic_episode(seq).to_envelope(cfg_hash))
        wait_acked(client, 60)
        # let it train and checkpoint on those, then kill it without any chance to clean up
        wait_until(
            (run / "checkpoints" / "latest.pt").exists, 60, what="the first checkpoint", interval_s=0.1
        )
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        # the collector keeps going while the learner is away: episodes are spooled, never waited on
        for seq in range(3, 6):
            t0 = time.monotonic()
            client.send_episode(seq, synthetic_episode(seq).to_envelope(cfg_hash))
            assert time.monotonic() - t0 < 1.0
        assert len(client.spool) == 3
        proc = start_learner(run, cfg, port, resume=True)
        wait_acked(client, 60)

        def caught_up() -> bool:  # training goes on from the checkpoint until it has caught up
            updates = read_csv(run / "updates.csv")
            return bool(updates) and int(updates[-1]["update"]) >= 160

        wait_until(caught_up, 60, what="update 160 in updates.csv", interval_s=0.2)
    finally:
        client.close()
        proc.send_signal(signal.SIGTERM)
        out = proc.communicate(timeout=30)[0].decode()
    assert proc.returncode == 0, out
    inbox = Inbox(run / "replay")
    assert sorted(seq for _, seq in inbox._seen) == list(range(6))
    rows = read_csv(run / "metrics.csv")
    assert [int(r["episode"]) for r in rows] == [0, 1, 2, 3, 4, 5]  # no row written twice after the restart
    assert int(rows[-1]["total_steps"]) == 180
    updates = read_csv(run / "updates.csv")
    assert [int(u["update"]) for u in updates] == list(range(1, 161))  # caught up, each update logged once
