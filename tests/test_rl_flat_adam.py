"""FlatAdam reproduces torch.optim.Adam exactly, including per-group learning rates and skipped groups."""

from __future__ import annotations

import copy

import pytest
import torch

from minitaur_hil.rl.flat_adam import FlatAdam, flatten_parameters


@pytest.mark.parametrize("fused", [False, True], ids=["elementwise", "fused"])
def test_matches_torch_adam_bit_for_bit(fused: bool) -> None:
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.ReLU(), torch.nn.Linear(7, 1))
    head = torch.nn.Linear(5, 2)
    ref_net, ref_head = copy.deepcopy(net), copy.deepcopy(head)
    ref = torch.optim.Adam(
        [
            {"params": list(ref_net.parameters()), "lr": 1e-2},
            {"params": list(ref_head.parameters()), "lr": 3e-3},
        ],
        fused=fused,
    )
    flat, grad, segs = flatten_parameters(
        [("net", list(net.parameters())), ("head", list(head.parameters()))]
    )
    segs[0].lr, segs[1].lr = 1e-2, 3e-3
    opt = FlatAdam(flat, grad, segs, fused=fused)
    assert flat.numel() == sum(p.numel() for p in [*net.parameters(), *head.parameters()])
    for i in range(25):
        x = torch.randn(16, 5)
        skip_head = i % 3 == 1
        opt.zero_grad()
        ref.zero_grad(set_to_none=True)
        for n, h in ((net, head), (ref_net, ref_head)):
            loss = n(x).square().mean() + (0.0 if skip_head else h(x).abs().mean())
            loss.backward()  # type: ignore[union-attr]
        opt.step(("net",) if skip_head else None)
        ref.step()
        for a, b in zip(
            [*net.parameters(), *head.parameters()],
            [*ref_net.parameters(), *ref_head.parameters()],
            strict=True,
        ):
            assert torch.equal(a, b)
    assert [s.step for s in opt.segments] == [25, 25 - 8]

    state = opt.state_dict()
    other = FlatAdam(flat.clone(), torch.zeros_like(grad), copy.deepcopy(segs))
    other.load_state_dict(state)
    assert torch.equal(other.exp_avg_sq, opt.exp_avg_sq) and [s.step for s in other.segments] == [25, 17]
