"""Checkpoints: atomic, weights-only, complete; exact resume across a fresh process, bit for bit on CPU."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from minitaur_hil.rl.checkpoint import load_checkpoint, save_checkpoint
from minitaur_hil.rl.config import SACConfig
from minitaur_hil.rl.replay import ReplayBuffer
from minitaur_hil.rl.sac import SACAgent

# One worker script for all three runs. Episodes come from numpy's global RNG and the critics use dropout
# (masks from the agent's generator), so a resume that forgot numpy's RNG state, the sampler state, the agent's
# generator, the optimiser moments or log alpha would diverge.
WORKER = textwrap.dedent(
    """
    import random, sys
    import numpy as np, torch
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(1)
    from minitaur_hil.rl.checkpoint import load_checkpoint, save_checkpoint
    from minitaur_hil.rl.config import SACConfig
    from minitaur_hil.rl.replay import ReplayBuffer
    from minitaur_hil.rl.sac import SACAgent

    mode, replay_dir, ckpt, out, n = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4], int(sys.argv[5])
    precision = sys.argv[6]
    OBS, ACT = 10, 3
    cfg = SACConfig(hidden_sizes=(64, 64), batch_size=64, critic_dropout=0.01, critic_layer_norm=True)

    def add_episode(buf):
        t = 25
        buf.add_episode(np.random.normal(size=(t, OBS)), np.random.uniform(-1, 1, (t, ACT)),
                        np.random.normal(size=t), np.random.normal(size=(t, OBS)), random.random() < 0.5, True)

    def run(agent, buf, k, counters):
        for i in range(k):
            if i % 5 == 0:
                add_episode(buf)
                counters["episodes"] += 1
                counters["env_steps"] += 25
            agent.update(buf.sample(cfg.batch_size))
            counters["updates"] += 1

    if mode in ("full", "first"):
        np.random.seed(0); random.seed(0); torch.manual_seed(0)
        buf = ReplayBuffer(200, OBS, ACT, seed=1)  # 200 < 2N/5*25: the ring wraps
        agent = SACAgent(OBS, ACT, cfg, seed=2, precision=precision)
        counters = {"episodes": 0, "env_steps": 0, "updates": 0}
        for _ in range(4):
            add_episode(buf)
        run(agent, buf, 2 * n if mode == "full" else n, counters)
        if mode == "first":
            save_checkpoint(ckpt, agent, replay=buf, replay_contents=True, counters=counters)
            sys.exit(0)
    else:  # "second": a fresh process, different seeds everywhere, then restore
        np.random.seed(123); random.seed(123); torch.manual_seed(123)
        buf = ReplayBuffer(200, OBS, ACT, seed=99)  # refilled from the checkpoint
        agent = SACAgent(OBS, ACT, cfg, seed=77, precision=precision)
        counters = load_checkpoint(ckpt, agent, replay=buf).counters
        run(agent, buf, n, counters)
    state = agent.state_dict()
    state["counters"] = counters
    state["rng_after"] = [torch.rand(3), torch.from_numpy(np.random.rand(3)), random.random()]
    state["next_sample"] = torch.from_numpy(buf.sample(8).obs)
    state["replay_rewards"] = torch.from_numpy(buf.rewards.copy())
    torch.save(state, out)
    """
)


def flatten(obj: object, prefix: str = "") -> dict[str, object]:
    if isinstance(obj, dict):
        out: dict[str, object] = {}
        for k, v in obj.items():
            out.update(flatten(v, f"{prefix}/{k}"))
        return out
    if isinstance(obj, list | tuple):
        out = {}
        for i, v in enumerate(obj):
            out.update(flatten(v, f"{prefix}/{i}"))
        return out
    return {prefix: obj}


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_exact_resume_in_fresh_process(tmp_path: Path, precision: str) -> None:
    """bf16 too: its matmuls round their inputs, but every tensor of the state is fp32, so a resume is exact."""
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    n = 30

    def run(*args: str) -> None:
        subprocess.run([sys.executable, str(script), *args, str(n), precision], check=True, timeout=240)

    ckpt = tmp_path / "ckpt" / "latest.pt"
    run("full", str(tmp_path / "replay_a"), "-", str(tmp_path / "full.pt"))
    run("first", str(tmp_path / "replay_b"), str(ckpt), "-")
    run("second", str(tmp_path / "replay_b"), str(ckpt), str(tmp_path / "resumed.pt"))
    full = flatten(torch.load(tmp_path / "full.pt", weights_only=True))
    resumed = flatten(torch.load(tmp_path / "resumed.pt", weights_only=True))
    assert full.keys() == resumed.keys()
    assert any("optimizer/segments/alpha/exp_avg" in k for k in full)
    for key, value in full.items():
        other = resumed[key]
        if isinstance(value, torch.Tensor):
            assert isinstance(other, torch.Tensor) and torch.equal(value, other), key
        else:
            assert value == other, key
    assert full["/counters/updates"] == 2 * n
    agent_state = ("/actor/", "/critic/", "/critic_target/", "/log_alpha", "/optimizer/")
    floats = [v for k, v in full.items() if k.startswith(agent_state) and isinstance(v, torch.Tensor)]
    assert floats and all(v.dtype == torch.float32 for v in floats if v.is_floating_point())


def test_checkpoint_is_complete_and_weights_only(tmp_path: Path) -> None:
    cfg = SACConfig(hidden_sizes=(16,), batch_size=8)
    agent = SACAgent(4, 2, cfg, seed=0)
    buf = ReplayBuffer(50, 4, 2, seed=0)
    buf.add_episode(np.ones((10, 4)), np.zeros((10, 2)), np.ones(10), np.ones((10, 4)), True, False)
    for _ in range(3):
        agent.update(buf.sample(8))
    path = save_checkpoint(
        tmp_path / "c.pt", agent, replay=buf, counters={"episodes": 7}, extra={"note": "x"}
    )
    payload = torch.load(path, weights_only=True)
    assert set(payload["agent"]) == {
        "actor",
        "critic",
        "critic_target",
        "log_alpha",
        "optimizer",
        "generator",
        "num_updates",
    }
    segments = payload["agent"]["optimizer"]["segments"]
    assert list(segments) == ["actor", "critic", "alpha"]
    assert (
        segments["alpha"]["step"] == 3 and segments["alpha"]["exp_avg_sq"].numel() == 1
    )  # temperature's Adam
    assert segments["alpha"]["exp_avg_sq"].item() > 0
    assert set(payload["rng"]) >= {"torch", "numpy", "python"}
    assert payload["replay"]["transitions_added"] == 10
    assert not any(p.name.startswith(".tmp") for p in tmp_path.iterdir())

    fresh = SACAgent(4, 2, cfg, seed=5)
    info = load_checkpoint(path, fresh, replay=buf)
    assert info.counters == {"episodes": 7} and info.extra == {"note": "x"}
    assert fresh.num_updates == 3 and torch.equal(fresh.log_alpha, agent.log_alpha)
    for a, b in zip(agent.critic_target.parameters(), fresh.critic_target.parameters(), strict=True):
        assert torch.equal(a, b)

    with pytest.raises(ValueError, match="config hash"):
        load_checkpoint(path, SACAgent(4, 2, SACConfig(hidden_sizes=(16,), batch_size=8, gamma=0.9)))
    with pytest.raises(ValueError, match="dims"):
        load_checkpoint(path, SACAgent(5, 2, cfg))


def test_overwrite_keeps_old_file_until_complete(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    agent = SACAgent(4, 2, SACConfig(hidden_sizes=(16,)), seed=0)
    path = save_checkpoint(tmp_path / "c.pt", agent, counters={"step": 1})
    original = path.read_bytes()

    class InjectedWriteError(Exception):
        pass

    # Fail inside the write: the previous checkpoint must survive untouched and no temp file remain.
    bad_extra = {"value": torch.ones(2)}
    real_save = torch.save

    def failing_save(obj: object, f: object) -> None:
        real_save(obj, f)  # type: ignore[arg-type]
        raise InjectedWriteError

    monkeypatch.setattr(torch, "save", failing_save)
    with pytest.raises(InjectedWriteError):
        save_checkpoint(path, agent, counters={"step": 2}, extra=bad_extra)
    monkeypatch.undo()
    assert path.read_bytes() == original
    assert [p.name for p in tmp_path.iterdir()] == ["c.pt"]
