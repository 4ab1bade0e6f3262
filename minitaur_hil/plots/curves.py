"""The run figures of ``minitaur-hil plot``: learning curves, the temperature and entropy, Q values and losses, falls
and end reasons, and a one-page summary. Several runs (seeds) are drawn as their mean with a ±1 std band and
each run as a thin line; values are bin means over episodes (or gradient steps).

Figures are built on :class:`matplotlib.figure.Figure` directly (no pyplot, no GUI backend): headless by design.
"""

from __future__ import annotations

import warnings
from collections import Counter
from collections.abc import Callable, Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter

from minitaur_hil.plots.runs import FloatArray, RunSeries, binned

__all__ = ["episodes_figure", "learning_figure", "summary_figure", "training_figure"]

PAPER_SPEED_M_S = 0.32  # the paper's Minitaur after 160k steps
BINS = 40
Getter = Callable[[RunSeries], tuple[FloatArray, FloatArray]]


def _edges(
    runs: Sequence[RunSeries], x_of: Callable[[RunSeries], FloatArray], bins: int = BINS
) -> FloatArray:
    """Bin edges from 0 to the largest x; at most ``bins`` bins, and at least two points of the sparsest run per
    bin on average, so that no bin of a run is empty for lack of data."""
    sizes = [len(x_of(r)) for r in runs if len(x_of(r))]
    high = max((float(np.nanmax(x_of(r))) for r in runs if len(x_of(r))), default=1.0)
    count = max(1, min(bins, min(sizes, default=2) // 2))
    return np.linspace(0.0, max(high, 1.0) * (1 + 1e-9), count + 1)


def band(
    ax: Axes, runs: Sequence[RunSeries], get: Getter, edges: FloatArray, label: str, color: str
) -> FloatArray:
    """Each run's bin means as a thin line, their mean as a thick one and ±1 std as a band; returns the mean."""
    centres = (edges[:-1] + edges[1:]) / 2
    per_run = []
    for run in runs:
        x, y = get(run)
        values = binned(x, y, edges)
        per_run.append(values)
        if len(runs) > 1:
            # A leading underscore keeps each run out of the legend; the label still names it.
            ax.plot(centres, values, color=color, lw=0.7, alpha=0.45, label=f"_{label}: {run.name}")
    stack = np.vstack(per_run) if per_run else np.full((1, len(centres)), np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a bin no run reached is NaN, not a warning
        mean = np.nanmean(stack, axis=0)
        std = np.nanstd(stack, axis=0) if len(runs) > 1 else None
    name = f"{label} (mean of {len(runs)} runs)" if len(runs) > 1 else label
    ax.plot(centres, mean, color=color, lw=2.0, label=name)
    if std is not None:
        ax.fill_between(centres, mean - std, mean + std, color=color, alpha=0.18, lw=0)
    return np.asarray(mean)


def _by_steps(column: str) -> Getter:
    return lambda r: (r.steps, r.episodes[column])


def _by_episodes(column: str) -> Getter:
    return lambda r: (r.episode_numbers, r.episodes[column])


def _updates(column: str) -> Getter:
    return lambda r: (r.updates.get("total_steps", np.zeros(0)), r.updates.get(column, np.zeros(0)))


def _evaluated(ax: Axes, runs: Sequence[RunSeries]) -> None:
    """The deterministic upright speed of each run's snapshots (`evaluate`), as markers, and their mean."""
    evaluated = [r for r in runs if r.evaluation]
    for run in evaluated:
        steps, speed = zip(*run.evaluation, strict=True)
        hidden = "_" if len(evaluated) > 1 else ""
        ax.plot(steps, speed, "o-", ms=3, lw=0.8, color="C3", alpha=0.5 if hidden else 1.0,
                label=f"{hidden}evaluated (deterministic, upright): {run.name}")  # fmt: skip
    if len(evaluated) > 1:
        grid = sorted({s for r in evaluated for s, _ in r.evaluation})
        curves = [np.array(r.evaluation, dtype=np.float64) for r in evaluated]
        # Only where every run was evaluated: a run that stopped at 30k says nothing about 160k.
        grid = [g for g in grid if all(c[0, 0] <= g <= c[-1, 0] for c in curves)]
        mean = [float(np.mean([np.interp(g, c[:, 0], c[:, 1]) for c in curves])) for g in grid]
        ax.plot(grid, mean, "-", lw=2.2, color="C3", label=f"evaluated (mean of {len(evaluated)} runs)")


def _paper_line(ax: Axes) -> None:
    ax.axhline(
        PAPER_SPEED_M_S, color="0.4", ls="--", lw=1, label=f"paper: {PAPER_SPEED_M_S} m/s at 160k steps"
    )


def _thousands(value: float, _position: int) -> str:
    return f"{value / 1000:g}k" if abs(value) >= 1000 else f"{value:g}"


def _finish(ax: Axes, title: str, xlabel: str, ylabel: str, legend: bool = True) -> None:
    ax.set_title(title, fontsize=10)
    ax.set_xlabel(xlabel)
    if xlabel.startswith("control steps"):
        ax.xaxis.set_major_formatter(FuncFormatter(_thousands))  # "80k", not "80000" running into "90000"
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    if legend:
        handles, labels = ax.get_legend_handles_labels()
        keep = [
            (h, lab) for h, lab in zip(handles, labels, strict=True) if ": " not in lab or "evaluated" in lab
        ]
        if keep:
            ax.legend(*zip(*keep, strict=True), fontsize=7, loc="best")


def _title(fig: Figure, what: str, runs: Sequence[RunSeries]) -> None:
    names = ", ".join(r.name for r in runs)
    fig.suptitle(f"{what} — {names}", fontsize=11)


def learning_figure(runs: Sequence[RunSeries]) -> Figure:
    """Return and forward speed against control steps and against episodes."""
    fig = Figure(figsize=(12, 8), layout="constrained")
    axes = fig.subplots(2, 2)
    steps = _edges(runs, lambda r: r.steps)
    episodes = _edges(runs, lambda r: r.episode_numbers)
    band(axes[0, 0], runs, _by_steps("return"), steps, "return", "C0")
    _finish(axes[0, 0], "Episode return against steps", "control steps collected", "return per episode")
    band(axes[0, 1], runs, _by_episodes("return"), episodes, "return", "C0")
    _finish(axes[0, 1], "Episode return against episodes", "episode", "return per episode")
    band(axes[1, 0], runs, _by_steps("speed_m_s"), steps, "training episodes (stochastic, all steps)", "C2")
    _evaluated(axes[1, 0], runs)
    _paper_line(axes[1, 0])
    _finish(axes[1, 0], "Forward speed against steps", "control steps collected", "forward speed (m/s)")
    band(axes[1, 1], runs, _by_episodes("speed_m_s"), episodes, "training episodes (stochastic)", "C2")
    _paper_line(axes[1, 1])
    _finish(axes[1, 1], "Forward speed against episodes", "episode", "forward speed (m/s)")
    _title(fig, "Learning curves", runs)
    return fig


def training_figure(runs: Sequence[RunSeries]) -> Figure:
    """SAC's internals against steps: the temperature α, the expected entropy against its target, Q values and
    losses (block means of updates.csv)."""
    fig = Figure(figsize=(12, 8), layout="constrained")
    axes = fig.subplots(2, 2)
    edges = _edges(runs, lambda r: r.updates.get("total_steps", np.zeros(0)))
    band(axes[0, 0], runs, _updates("alpha"), edges, "α", "C4")
    axes[0, 0].set_yscale("log")
    _finish(axes[0, 0], "Temperature α", "control steps collected", "α (log scale)")
    band(axes[0, 1], runs, _updates("entropy"), edges, "expected entropy −E[log π]", "C1")
    band(axes[0, 1], runs, _updates("target_entropy"), edges, "target entropy", "0.3")
    _finish(axes[0, 1], "Policy entropy against its target", "control steps collected", "entropy (nats)")
    band(axes[1, 0], runs, _updates("q1"), edges, "Q1(s, a) on replay batches", "C0")
    band(axes[1, 0], runs, _updates("q_pi"), edges, "Q(s, π(s))", "C2")
    band(axes[1, 0], runs, _updates("target_q"), edges, "TD target", "C3")
    _finish(axes[1, 0], "Q values", "control steps collected", "Q")
    band(axes[1, 1], runs, _updates("critic_loss"), edges, "critic loss", "C0")
    band(axes[1, 1], runs, _updates("actor_loss"), edges, "actor loss", "C1")
    axes[1, 1].set_yscale("symlog")
    _finish(axes[1, 1], "Losses", "control steps collected", "loss (symlog)")
    _title(fig, "SAC: temperature, entropy, Q values, losses", runs)
    return fig


def end_reason_counts(runs: Sequence[RunSeries], per: int) -> tuple[FloatArray, dict[str, FloatArray]]:
    """Episodes ending for each reason in bins of ``per`` episodes, summed over the runs: (bin starts, counts)."""
    longest = max((len(r.end_reasons) for r in runs), default=0)
    starts = np.arange(0, max(longest, 1), per, dtype=np.float64)
    reasons = sorted({reason for r in runs for reason in r.end_reasons})
    counts = {reason: np.zeros(len(starts)) for reason in reasons}
    for run in runs:
        for i, reason in enumerate(run.end_reasons):
            counts[reason][i // per] += 1
    return starts, counts


def episodes_figure(runs: Sequence[RunSeries], per: int = 10) -> Figure:
    """Falls per episode and why episodes ended, against episodes."""
    fig = Figure(figsize=(12, 7), layout="constrained")
    top, bottom = fig.subplots(2, 1, sharex=True)
    edges = _edges(
        runs,
        lambda r: r.episode_numbers,
        bins=max(1, int(max((len(r.end_reasons) for r in runs), default=1) // per)),
    )
    band(top, runs, _by_episodes("terminated"), edges, "fall rate", "C3")
    top.set_ylim(-0.05, 1.05)
    _finish(top, f"Falls (terminal episodes), share per {per} episodes", "episode", "fall rate")
    starts, counts = end_reason_counts(runs, per)
    base = np.zeros(len(starts))
    for i, (reason, values) in enumerate(sorted(counts.items())):
        bottom.bar(starts + per / 2, values, width=per * 0.9, bottom=base, color=f"C{i % 10}", label=reason)
        base = base + values
    _finish(bottom, f"End reasons per {per} episodes (summed over {len(runs)} run(s))", "episode", "episodes")
    _title(fig, "Falls and end reasons", runs)
    return fig


def summary_figure(runs: Sequence[RunSeries]) -> Figure:
    """One page: return and speed against steps, α and entropy, falls, and the final numbers."""
    fig = Figure(figsize=(14, 8.5), layout="constrained")
    axes = fig.subplots(2, 3)
    steps = _edges(runs, lambda r: r.steps)
    band(axes[0, 0], runs, _by_steps("return"), steps, "return", "C0")
    _finish(axes[0, 0], "Episode return", "control steps collected", "return per episode")
    band(axes[0, 1], runs, _by_steps("speed_m_s"), steps, "training episodes (stochastic)", "C2")
    _evaluated(axes[0, 1], runs)
    _paper_line(axes[0, 1])
    _finish(axes[0, 1], "Forward speed", "control steps collected", "forward speed (m/s)")
    updates = _edges(runs, lambda r: r.updates.get("total_steps", np.zeros(0)))
    band(axes[0, 2], runs, _updates("alpha"), updates, "α", "C4")
    axes[0, 2].set_yscale("log")
    _finish(axes[0, 2], "Temperature α", "control steps collected", "α (log scale)")
    band(axes[1, 0], runs, _updates("entropy"), updates, "expected entropy", "C1")
    band(axes[1, 0], runs, _updates("target_entropy"), updates, "target", "0.3")
    _finish(axes[1, 0], "Entropy against its target", "control steps collected", "entropy (nats)")
    band(axes[1, 1], runs, _by_steps("terminated"), steps, "fall rate", "C3")
    axes[1, 1].set_ylim(-0.05, 1.05)
    _finish(axes[1, 1], "Falls per episode", "control steps collected", "fall rate")
    _summary_text(axes[1, 2], runs)
    _title(fig, "Training summary", runs)
    return fig


def _summary_text(ax: Axes, runs: Sequence[RunSeries]) -> None:
    ax.axis("off")
    lines = ["run        steps  episodes  falls  last eval m/s"]
    for run in runs:
        falls = int(np.nansum(run.episodes["terminated"])) if len(run.episode_numbers) else 0
        last = f"{run.evaluation[-1][1]:.3f}" if run.evaluation else "-"
        steps = int(run.steps[-1]) if len(run.steps) else 0
        lines.append(f"{run.name[:10]:<10} {steps:>6,} {len(run.end_reasons):>9} {falls:>6} {last:>14}")
    reasons = Counter(reason for r in runs for reason in r.end_reasons)
    lines += ["", "end reasons: " + ", ".join(f"{k} {v}" for k, v in reasons.most_common())]
    ax.text(0.0, 1.0, "\n".join(lines), family="monospace", fontsize=8, va="top", transform=ax.transAxes)
    ax.set_title("Numbers", fontsize=10)
