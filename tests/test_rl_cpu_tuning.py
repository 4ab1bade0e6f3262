"""CPU tuning: malloc thresholds that remove the per-update page faults, and the learner's thread count."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent(
    """
    import resource, sys
    import numpy as np
    from minitaur_hil.rl.config import SACConfig
    from minitaur_hil.rl.replay import Batch
    from minitaur_hil.rl.sac import SACAgent
    rng = np.random.default_rng(0)
    n = 256
    batch = Batch(rng.normal(size=(n, 112)).astype(np.float32), rng.uniform(-1, 1, (n, 8)).astype(np.float32),
                  rng.normal(size=n).astype(np.float32), rng.normal(size=(n, 112)).astype(np.float32),
                  np.zeros(n, np.float32), np.zeros(n, np.float32))
    agent = SACAgent(112, 8, SACConfig(), seed=0, tune_allocator=sys.argv[1] == "1")
    for _ in range(10):
        agent.update(batch)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(20):
        agent.update(batch)
    print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 20)
    """
)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt")
def test_tuned_allocator_has_almost_no_page_faults_per_update() -> None:
    def faults(tuned: bool) -> float:
        out = subprocess.run(
            [sys.executable, "-c", SCRIPT, "1" if tuned else "0"], capture_output=True, text=True, check=True
        )
        return float(out.stdout.strip())

    # The fewest of two runs each: a busy machine adds a few faults to a run now and then (22.7 once beside a
    # training, against 20), never the thousands the untuned allocator costs.
    tuned, untuned = min(faults(True), faults(True)), min(faults(False), faults(False))
    assert tuned < 20, tuned
    assert untuned > 10 * max(tuned, 1.0), (tuned, untuned)


@pytest.mark.parametrize(("threads", "intra_op", "split"), [(1, 1, False), (2, 1, True), (5, 2, True)])
def test_learner_threads_splits_the_update_from_two_threads(threads: int, intra_op: int, split: bool) -> None:
    import torch

    from minitaur_hil.rl.cpu_tuning import learner_threads

    before = torch.get_num_threads()
    try:
        assert learner_threads(threads) is split
        assert torch.get_num_threads() == intra_op
    finally:
        torch.set_num_threads(before)


def test_learner_threads_refuses_zero() -> None:
    from minitaur_hil.rl.cpu_tuning import learner_threads

    with pytest.raises(ValueError, match="threads must be >= 1"):
        learner_threads(0)


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity on this platform")
def test_available_cores_follows_the_affinity_mask_not_the_machine() -> None:
    from minitaur_hil.rl.cpu_tuning import available_cores

    before = os.sched_getaffinity(0)
    try:
        os.sched_setaffinity(0, {min(before)})  # as taskset -c or a 1-CPU container would
        assert available_cores() == 1
    finally:
        os.sched_setaffinity(0, before)
    assert available_cores() == len(before)
