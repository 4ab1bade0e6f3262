"""SACAgent: the single-backward update gives each parameter exactly its own SAC gradient; targets, flags,
temperature, DroQ and the actor interval behave as configured."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import torch

from minitaur_hil.rl.config import SACConfig
from minitaur_hil.rl.replay import Batch
from minitaur_hil.rl.sac import METRIC_KEYS, SACAgent

OBS, ACT, B = 6, 3, 32


def make_batch(seed: int, n: int = B, terminated: float = 0.0) -> Batch:
    rng = np.random.default_rng(seed)
    return Batch(
        rng.normal(size=(n, OBS)).astype(np.float32),
        rng.uniform(-1, 1, size=(n, ACT)).astype(np.float32),
        rng.normal(size=n).astype(np.float32),
        rng.normal(size=(n, OBS)).astype(np.float32),
        np.full(n, terminated, dtype=np.float32),
        np.zeros(n, dtype=np.float32),
    )


def small_cfg(**kw: object) -> SACConfig:
    return SACConfig(hidden_sizes=(32, 32), batch_size=B, **kw)  # type: ignore[arg-type]


def reference_grads(agent: SACAgent, batch: Batch, gen_state: torch.Tensor) -> dict[str, list[torch.Tensor]]:
    """The textbook SAC gradients: each loss differentiated on its own (critics not detached)."""
    gen = torch.Generator().set_state(gen_state)
    obs, act, rew, nobs, term = (torch.as_tensor(x) for x in batch[:5])
    alpha = agent.log_alpha.detach().exp()
    # The agent's order of draws: both action noises, then the masks of target, J_Q and J_pi.
    noise_next, noise_pi = torch.randn(B, ACT, generator=gen), torch.randn(B, ACT, generator=gen)
    m_target, m_q, m_pi = (agent.critic.dropout_masks(B, gen) for _ in range(3))
    with torch.no_grad():
        na, nlogp = agent.actor.sample_from_noise(nobs, noise_next)
        q_next = agent.critic_target(nobs, na, masks=m_target).min(0).values
        y = rew + agent.cfg.gamma * (1 - term) * (q_next - alpha * nlogp)
    q = agent.critic(obs, act, masks=m_q)
    critic_loss = 0.5 * ((q[0] - y).square().mean() + (q[1] - y).square().mean())
    a_pi, logp = agent.actor.sample_from_noise(obs, noise_pi)
    actor_loss = (alpha * logp - agent.critic(obs, a_pi, masks=m_pi).min(0).values).mean()
    alpha_loss = -(agent.log_alpha * (logp.detach() + agent.target_entropy)).mean()
    return {
        "critic": list(torch.autograd.grad(critic_loss, list(agent.critic.parameters()))),
        "actor": list(torch.autograd.grad(actor_loss, list(agent.actor.parameters()))),
        "alpha": list(torch.autograd.grad(alpha_loss, [agent.log_alpha])),
    }


@pytest.mark.parametrize("split", [False, True], ids=["serial", "split"])
@pytest.mark.parametrize("droq", [False, True])
def test_single_backward_matches_separate_losses(droq: bool, split: bool) -> None:
    # A large dropout rate, so that a mask applied in the wrong place changes every gradient.
    cfg = small_cfg(critic_dropout=0.2 if droq else 0.0, critic_layer_norm=droq)
    agent = SACAgent(OBS, ACT, cfg, seed=0, split_update=split)
    assert agent.split_update is split
    for i in range(3):  # move away from the initial point so every term is non-trivial
        agent.update(make_batch(i))
    batch = make_batch(10)
    ref_agent = SACAgent(OBS, ACT, cfg, seed=1)
    ref_agent.load_state_dict(agent.state_dict())
    expected = reference_grads(ref_agent, batch, agent.generator.get_state())
    agent.update(batch)
    got = {
        "critic": [p.grad for p in agent.critic.parameters()],
        "actor": [p.grad for p in agent.actor.parameters()],
        "alpha": [agent.log_alpha.grad],
    }
    for group, grads in expected.items():
        for g_ref, g in zip(grads, got[group], strict=True):
            assert g is not None
            torch.testing.assert_close(g, g_ref, rtol=1e-5, atol=1e-6, msg=group)


@pytest.fixture
def one_intra_op_thread() -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize("dropout", [0.0, 0.1], ids=["sac", "droq"])
@pytest.mark.parametrize("interval", [1, 2])
@pytest.mark.usefixtures("one_intra_op_thread")
def test_split_update_is_bit_identical_to_the_serial_one(
    interval: int, dropout: float, precision: str
) -> None:
    cfg = small_cfg(
        actor_update_interval=interval, alpha_lr=1e-2, critic_dropout=dropout, critic_layer_norm=dropout > 0
    )
    serial = SACAgent(OBS, ACT, cfg, seed=4, precision=precision)  # type: ignore[arg-type]
    split = SACAgent(OBS, ACT, cfg, seed=4, split_update=True, precision=precision)  # type: ignore[arg-type]
    try:
        for i in range(6):
            m_serial, m_split = serial.update(make_batch(i)), split.update(make_batch(i))
            m_serial.pop("update_time_s"), m_split.pop("update_time_s")
            assert m_serial.keys() == m_split.keys()
            for key, value in m_serial.items():
                assert value == m_split[key] or (math.isnan(value) and math.isnan(m_split[key])), key
        assert split._policy_thread is not None  # the policy half did run on its own thread
        for a, b in zip(
            serial.state_dict()["actor"].values(), split.state_dict()["actor"].values(), strict=True
        ):
            assert torch.equal(a, b)
        for a, b in zip(serial.critic_target.parameters(), split.critic_target.parameters(), strict=True):
            assert torch.equal(a, b)
        assert torch.equal(serial.log_alpha, split.log_alpha)
        assert torch.equal(serial.generator.get_state(), split.generator.get_state())
    finally:
        split.close()
        split.close()  # idempotent
    assert split._policy_thread is None


def test_split_update_propagates_an_error_of_the_policy_half(monkeypatch: pytest.MonkeyPatch) -> None:
    agent = SACAgent(OBS, ACT, small_cfg(), seed=0, split_update=True)

    def broken(*args: object) -> None:
        raise FloatingPointError("policy half failed")

    monkeypatch.setattr(agent, "_policy_half", broken)
    with pytest.raises(FloatingPointError, match="policy half failed"):
        agent.update(make_batch(0))
    monkeypatch.undo()
    assert math.isfinite(agent.update(make_batch(1))["actor_loss"])  # the agent goes on

    def slow_policy_half(*args: Any) -> Any:
        time.sleep(0.2)
        finished.append(True)
        return half(*args)

    def broken_critic_half(*args: object) -> None:
        raise FloatingPointError("critic half failed")

    half, finished = agent._policy_half, list[bool]()
    monkeypatch.setattr(agent, "_policy_half", slow_policy_half)
    monkeypatch.setattr(agent, "_critic_half", broken_critic_half)
    with pytest.raises(FloatingPointError, match="critic half failed"):
        agent.update(make_batch(2))
    assert finished == [True]  # the policy half had ended before the error left update()
    agent.close()


def test_dropout_masks_come_from_the_agents_generator_only() -> None:
    """Two DroQ agents of one seed agree whatever torch's global generator does; the global one is not drawn."""
    cfg = small_cfg(critic_dropout=0.1, critic_layer_norm=True)
    a, b = SACAgent(OBS, ACT, cfg, seed=3), SACAgent(OBS, ACT, cfg, seed=3)
    torch.manual_seed(0)
    global_before = torch.get_rng_state()
    m_a = a.update(make_batch(0))
    assert torch.equal(torch.get_rng_state(), global_before)
    torch.manual_seed(12345)
    m_b = b.update(make_batch(0))
    m_a.pop("update_time_s"), m_b.pop("update_time_s")
    assert m_a == m_b
    masks = a.critic.dropout_masks(4096, a.generator)
    assert masks is not None and len(masks) == 2
    assert torch.unique(masks[0]).tolist() == [0.0, pytest.approx(1 / 0.9)]
    assert float((masks[0] == 0).float().mean()) == pytest.approx(0.1, abs=0.01)
    with pytest.raises(ValueError, match="need the masks"):
        a.critic(torch.zeros(2, OBS), torch.zeros(2, ACT))


def test_targets_follow_by_polyak_tau() -> None:
    agent = SACAgent(OBS, ACT, small_cfg(tau=0.1), seed=0)
    before = [p.detach().clone() for p in agent.critic_target.parameters()]
    agent.update(make_batch(0))
    for t0, t1, p in zip(before, agent.critic_target.parameters(), agent.critic.parameters(), strict=True):
        torch.testing.assert_close(t1, 0.9 * t0 + 0.1 * p.detach())


def test_terminal_does_not_bootstrap_but_truncation_does() -> None:
    agent = SACAgent(OBS, ACT, small_cfg(), seed=0)
    m_term = SACAgent(OBS, ACT, small_cfg(), seed=0).update(make_batch(0, terminated=1.0))
    rew_mean = float(make_batch(0).rewards.mean())
    assert m_term["target_q"] == pytest.approx(rew_mean, abs=1e-6)
    truncated = make_batch(0)._replace(truncated=np.ones(B, dtype=np.float32))
    m_trunc = agent.update(truncated)
    assert abs(m_trunc["target_q"] - rew_mean) > 1e-3


def test_metrics_and_temperature_moves_toward_target() -> None:
    agent = SACAgent(OBS, ACT, small_cfg(alpha_lr=1e-2), seed=0)
    m = agent.update(make_batch(0))
    assert set(m) == {*METRIC_KEYS, "update_time_s"}
    assert all(math.isfinite(v) for v in m.values())
    assert m["target_entropy"] == -ACT
    assert m["alpha"] == pytest.approx(1.0)  # alpha before the step
    # A fresh policy's entropy is far above -|A|, so alpha must fall.
    for i in range(20):
        m = agent.update(make_batch(i))
    assert m["entropy"] > -ACT and agent.alpha < 0.9


def test_alpha_loss_forms_differ_by_factor_alpha() -> None:
    a = SACAgent(OBS, ACT, small_cfg(init_log_alpha=math.log(0.5)), seed=0)
    b = SACAgent(OBS, ACT, small_cfg(init_log_alpha=math.log(0.5), alpha_loss="alpha"), seed=0)
    a.update(make_batch(0))
    b.update(make_batch(0))
    assert a.log_alpha.grad is not None and b.log_alpha.grad is not None
    torch.testing.assert_close(b.log_alpha.grad, 0.5 * a.log_alpha.grad)


def test_actor_update_interval_and_droq() -> None:
    agent = SACAgent(OBS, ACT, SACConfig.droq(utd_ratio=4, hidden_sizes=(32, 32)), seed=0)
    assert agent.cfg.critic_dropout == 0.01 and agent.cfg.critic_layer_norm
    actor_before = [p.detach().clone() for p in agent.actor.parameters()]
    m0 = agent.update(make_batch(0))  # update 0: actor included
    assert math.isfinite(m0["actor_loss"])
    actor_after0 = [p.detach().clone() for p in agent.actor.parameters()]
    assert any(not torch.equal(x, y) for x, y in zip(actor_before, actor_after0, strict=True))
    for i in range(1, 4):  # updates 1..3: critics only
        m = agent.update(make_batch(i))
        assert math.isnan(m["actor_loss"]) and math.isfinite(m["critic_loss"])
    for x, y in zip(actor_after0, agent.actor.parameters(), strict=True):
        assert torch.equal(x, y)


def test_act_shapes_range_and_determinism() -> None:
    agent = SACAgent(OBS, ACT, small_cfg(), seed=0)
    obs = np.random.default_rng(0).normal(size=(50, OBS)).astype(np.float32)
    a = agent.act(obs)
    assert a.shape == (50, ACT) and a.dtype == np.float32 and np.all(np.abs(a) < 1)
    assert agent.act(obs[0]).shape == (ACT,)
    np.testing.assert_array_equal(agent.act(obs, deterministic=True), agent.act(obs, deterministic=True))
    assert not np.array_equal(agent.act(obs), agent.act(obs))
    same = SACAgent(OBS, ACT, small_cfg(), seed=0)
    np.testing.assert_array_equal(same.act(obs, deterministic=True), agent.act(obs, deterministic=True))


def test_log_prob_matches_torch_distributions() -> None:
    agent = SACAgent(OBS, ACT, small_cfg(), seed=0)
    obs = torch.randn(64, OBS)
    gen = torch.Generator().manual_seed(3)
    a, logp = agent.actor.sample(obs, gen)
    mean, log_std = agent.actor(obs)
    base = torch.distributions.Normal(mean, log_std.exp())
    dist = torch.distributions.TransformedDistribution(base, [torch.distributions.TanhTransform()])
    torch.testing.assert_close(
        logp,
        dist.log_prob(a.clamp(-1 + 1e-6, 1 - 1e-6)).sum(-1),  # type: ignore[no-untyped-call]
        rtol=1e-3,
        atol=1e-3,
    )


def test_config_validation_and_hash() -> None:
    with pytest.raises(ValueError):
        SACConfig(tau=0.0)
    with pytest.raises(ValueError):
        SACConfig(alpha_loss="beta")  # type: ignore[arg-type]
    cfg = SACConfig()
    assert SACConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.config_hash() == SACConfig().config_hash() != SACConfig(gamma=0.98).config_hash()
    assert cfg.resolved_target_entropy(8) == -8.0
    with pytest.raises(ValueError, match="unknown"):
        SACConfig.from_dict({"gama": 0.9})


# -- bf16 matmuls (issue 23.1) ---------------------------------------------------------------------------------


def test_bf16_gradients_are_the_fp32_ones_to_bf16_rounding_and_the_state_stays_fp32() -> None:
    """Only the GEMMs' inputs are rounded (8 bits of mantissa): each gradient is within a few per cent of the
    fp32 one, far from it with the wrong sign or a wrong term, and every parameter, moment and target is fp32."""
    cfg = SACConfig(hidden_sizes=(64, 64), batch_size=B)
    fp32 = SACAgent(OBS, ACT, cfg, seed=0, precision="fp32")
    bf16 = SACAgent(OBS, ACT, cfg, seed=0, precision="bf16")
    assert bf16.precision == "bf16" and fp32.precision == "fp32"
    for i in range(3):
        fp32.update(make_batch(i))
    bf16.load_state_dict(fp32.state_dict())
    batch = make_batch(10)
    fp32.update(batch)
    metrics = bf16.update(batch)
    for name, a, b in (("critic", fp32.critic, bf16.critic), ("actor", fp32.actor, bf16.actor)):
        ga = torch.cat([p.grad.flatten() for p in a.parameters() if p.grad is not None])
        gb = torch.cat([p.grad.flatten() for p in b.parameters() if p.grad is not None])
        assert torch.linalg.vector_norm(ga - gb) < 0.05 * torch.linalg.vector_norm(ga), name
        assert float(torch.nn.functional.cosine_similarity(ga, gb, dim=0)) > 0.995, name
    assert all(math.isfinite(v) for k, v in metrics.items() if k != "update_time_s")
    state = bf16.state_dict()
    tensors = [*state["actor"].values(), *state["critic"].values(), *state["critic_target"].values()]
    tensors += [t for t in _tensors_in(state["optimizer"]) if t.is_floating_point()]
    assert (
        tensors and all(t.dtype == torch.float32 for t in tensors) and bf16.log_alpha.dtype == torch.float32
    )


def _tensors_in(obj: Any) -> Iterator[torch.Tensor]:
    if isinstance(obj, torch.Tensor):
        yield obj
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from _tensors_in(v)
    elif isinstance(obj, list | tuple):
        for v in obj:
            yield from _tensors_in(v)


def test_acting_is_fp32_whatever_the_update_runs_in() -> None:
    cfg = small_cfg()
    fp32, bf16 = SACAgent(OBS, ACT, cfg, seed=3), SACAgent(OBS, ACT, cfg, seed=3, precision="bf16")
    obs = make_batch(0).obs
    assert np.array_equal(fp32.act(obs, deterministic=True), bf16.act(obs, deterministic=True))


def test_auto_precision_is_bf16_only_where_the_cpu_multiplies_it_natively() -> None:
    from minitaur_hil.rl.cpu_tuning import cpu_has_native_bf16
    from minitaur_hil.rl.sac import resolve_precision

    zen4 = "processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f avx512_bf16 avx512_vnni\n"
    skylake = "processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f avx512bw avx512_vnni\n"
    graviton = "processor\t: 0\nFeatures\t: fp asimd bf16\n"
    assert cpu_has_native_bf16(zen4) and not cpu_has_native_bf16(skylake) and not cpu_has_native_bf16("")
    assert not cpu_has_native_bf16(graviton)  # Arm's bf16 is not what oneDNN's x86 kernels use
    cpu = torch.device("cpu")
    assert resolve_precision("fp32", cpu) == "fp32" and resolve_precision("bf16", cpu) == "bf16"
    assert resolve_precision("auto", cpu) == ("bf16" if cpu_has_native_bf16() else "fp32")
