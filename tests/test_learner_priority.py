"""Beside a real-time robot loop the overlapped learner yields the CPU (issue 24.5): measured with the emulator on 2
cores, a learner at the loop's priority starved it into can_timeout and imu_timeout trips in every episode once
learning began. In lockstep there are no deadlines, and the learner keeps its priority."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from minitaur_hil.config import config_hash, parse_robot_config
from minitaur_hil.system.config import TrainConfig
from minitaur_hil.system.learner_process import LEARNER_NICE, LearnerProcess, robot_runs_in_real_time
from minitaur_hil.system.rundir import RunDir

pytest.importorskip("torch")


@pytest.mark.parametrize(("clock", "yields"), [("realtime", True), ("lockstep", False)])
def test_the_learner_process_yields_to_a_real_time_loop(tmp_path: Path, clock: str, yields: bool) -> None:
    robot = parse_robot_config({"emulator": {"clock": clock}})
    assert robot_runs_in_real_time(robot) is yields
    train = TrainConfig(torch_threads=1, sac={"hidden_sizes": [8, 8], "batch_size": 8})
    RunDir(tmp_path).create()
    learner = LearnerProcess(tmp_path, robot, train, resume=False, cfg_hash=config_hash(robot))
    try:
        pid = learner._process.pid
        assert pid is not None
        mine = os.getpriority(os.PRIO_PROCESS, 0)
        expected = min(19, mine + LEARNER_NICE) if yields else mine
        assert os.getpriority(os.PRIO_PROCESS, pid) == expected
    finally:
        learner.close()


def test_a_robot_is_always_real_time() -> None:
    hardware = parse_robot_config({"mode": "hardware", "calibration": "c.toml", "mocap": {"required": False},
                                   "bus": {"spec": "socketcan:can0"}})  # fmt: skip
    assert robot_runs_in_real_time(hardware)
