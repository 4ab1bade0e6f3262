"""Adam over parameters that live in one flat buffer: a handful of large kernels per step instead of ~15 small
ones per tensor.

On a small CPU the learner's optimiser and Polyak steps are dominated by per-tensor dispatch (two critics, the
policy and the temperature are ~20 tensors). :func:`flatten_parameters` moves every parameter into a slice of
one contiguous buffer and binds its ``.grad`` to the matching slice of a flat gradient buffer (autograd then
accumulates into it in place). :class:`FlatAdam` applies torch's Adam formula (same bias correction and epsilon
placement as ``torch.optim.Adam``) segment by segment, each segment being one objective's parameters with its
own learning rate and step count, so a skipped policy update leaves the policy's moments untouched exactly as
``torch.optim.Adam`` skips a parameter without a gradient.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch


@dataclass
class Segment:
    """A named, contiguous slice [start, end) of the flat buffer with its own learning rate and step count."""

    name: str
    start: int
    end: int
    lr: float
    step: int = 0


def flatten_parameters(
    groups: Sequence[tuple[str, Sequence[torch.Tensor]]],
) -> tuple[torch.Tensor, torch.Tensor, list[Segment]]:
    """Rebind the parameters of each named group to consecutive slices of one flat buffer.

    Returns (flat params, flat grads, segments with lr 0 to be set by the caller). The tensors keep their
    identity (modules and their state_dict still work; ``load_state_dict`` copies in place).
    """
    params = [p for _, ps in groups for p in ps]
    if not params:
        raise ValueError("no parameters")
    device, dtype = params[0].device, params[0].dtype
    total = sum(p.numel() for p in params)
    flat = torch.empty(total, device=device, dtype=dtype)
    grad = torch.zeros(total, device=device, dtype=dtype)
    segments = []
    offset = 0
    for name, ps in groups:
        start = offset
        for p in ps:
            n = p.numel()
            view = flat[offset : offset + n].view_as(p)
            view.copy_(p.detach())
            p.data = view
            p.grad = grad[offset : offset + n].view_as(p)
            offset += n
        segments.append(Segment(name, start, offset, 0.0))
    return flat, grad, segments


def bind_to_flat(params: Sequence[torch.Tensor]) -> torch.Tensor:
    """Move parameters without gradients (target networks) into one flat buffer, e.g. for a one-op Polyak
    update; returns the buffer."""
    total = sum(p.numel() for p in params)
    flat = torch.empty(total, device=params[0].device, dtype=params[0].dtype)
    offset = 0
    for p in params:
        n = p.numel()
        view = flat[offset : offset + n].view_as(p)
        view.copy_(p.detach())
        p.data = view
        offset += n
    return flat


class FlatAdam:
    """Adam on a flat parameter buffer whose gradients accumulate into a flat gradient buffer.

    :param flat: parameter buffer (from :func:`flatten_parameters`).
    :param grad: gradient buffer bound to the parameters' ``.grad``.
    :param segments: named slices with their learning rates.
    :param fused: one torch fused-Adam kernel per segment run (``torch.optim.Adam(fused=True)``'s, bit for bit)
        instead of six elementwise passes: ~5 % of an SAC update on one CPU thread. ``None`` fuses where this
        torch has the kernel (2.4 and later on CPU).
    """

    def __init__(
        self,
        flat: torch.Tensor,
        grad: torch.Tensor,
        segments: Sequence[Segment],
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
        fused: bool | None = None,
    ) -> None:
        self.fused = hasattr(torch, "_fused_adam_") if fused is None else fused
        self.flat = flat
        self.grad = grad
        self.segments = list(segments)
        self.betas = betas
        self.eps = eps
        self.exp_avg = torch.zeros_like(flat)
        self.exp_avg_sq = torch.zeros_like(flat)
        self._by_name = {s.name: s for s in self.segments}

    def zero_grad(self) -> None:
        """Zero the flat gradient buffer in one op (the ``.grad`` views stay bound)."""
        self.grad.zero_()

    def step(self, names: Sequence[str] | None = None) -> None:
        """One Adam step on the named segments (all by default); adjacent segments that share lr and step
        count are updated as one slice."""
        active = self.segments if names is None else [self._by_name[n] for n in names]
        for seg in active:
            seg.step += 1
        runs: list[list[Segment]] = []
        for seg in sorted(active, key=lambda s: s.start):
            last = runs[-1][-1] if runs else None
            if last is not None and last.end == seg.start and last.lr == seg.lr and last.step == seg.step:
                runs[-1].append(seg)
            else:
                runs.append([seg])
        beta1, beta2 = self.betas
        with torch.no_grad():
            for run in runs:
                lo, hi, lr, t = run[0].start, run[-1].end, run[0].lr, run[0].step
                g, m, v, p = (x[lo:hi] for x in (self.grad, self.exp_avg, self.exp_avg_sq, self.flat))
                if self.fused:
                    step = torch.tensor(float(t), device=p.device)
                    torch._fused_adam_(
                        [p], [g], [m], [v], [], [step], amsgrad=False, lr=lr, beta1=beta1, beta2=beta2,
                        weight_decay=0.0, eps=self.eps, maximize=False,
                    )  # fmt: skip
                    continue
                m.lerp_(g, 1.0 - beta1)  # m = b1 m + (1 - b1) g, as torch's Adam writes it
                v.mul_(beta2).addcmul_(g, g, value=1.0 - beta2)
                bias1 = 1.0 - beta1**t
                bias2_sqrt = math.sqrt(1.0 - beta2**t)
                denom = v.sqrt().div_(bias2_sqrt).add_(self.eps)
                p.addcdiv_(m, denom, value=-lr / bias1)

    def state_dict(self) -> dict[str, Any]:
        """Moments and step count per segment (so each objective's optimiser state is visible by name)."""
        return {
            "betas": list(self.betas),
            "eps": self.eps,
            "segments": {
                s.name: {
                    "lr": s.lr,
                    "step": s.step,
                    "exp_avg": self.exp_avg[s.start : s.end].clone(),
                    "exp_avg_sq": self.exp_avg_sq[s.start : s.end].clone(),
                }
                for s in self.segments
            },
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` (segment names and sizes must match)."""
        segs = state["segments"]
        if set(segs) != set(self._by_name):
            raise ValueError(f"optimiser segments {sorted(segs)} != {sorted(self._by_name)}")
        for s in self.segments:
            saved = segs[s.name]
            if saved["exp_avg"].numel() != s.end - s.start:
                raise ValueError(f"optimiser segment {s.name!r} has another size")
            s.lr, s.step = float(saved["lr"]), int(saved["step"])
            self.exp_avg[s.start : s.end].copy_(saved["exp_avg"])
            self.exp_avg_sq[s.start : s.end].copy_(saved["exp_avg_sq"])
        self.betas = (float(state["betas"][0]), float(state["betas"][1]))
        self.eps = float(state["eps"])
