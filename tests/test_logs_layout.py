"""The shipped Foxglove layout: every panel is placed, every topic it shows is a channel of the episode logs."""

from __future__ import annotations

import json
from typing import Any

from typer.testing import CliRunner

from minitaur_hil.cli.main import app
from minitaur_hil.logs import channels
from minitaur_hil.logs.foxglove_layout import layout, layout_topics


def _leaves(node: Any) -> list[str]:
    if isinstance(node, str):
        return [node]
    assert node["direction"] in ("row", "column") and 0 < node["splitPercentage"] < 100
    return _leaves(node["first"]) + _leaves(node["second"])


def test_every_panel_is_placed_once_and_shows_logged_channels() -> None:
    doc = layout()
    leaves = _leaves(doc["layout"])
    assert len(leaves) == len(set(leaves)) and set(leaves) == set(doc["configById"])
    assert layout_topics(doc) <= set(channels.TOPICS)
    # Motor angles and torques, IMU, mocap, reward, safety and the 3D pose are all there.
    assert layout_topics(doc) >= {channels.MOTORS, channels.IMU, channels.MOCAP, channels.REWARD, channels.SAFETY,
                                  channels.BASE_POSE}  # fmt: skip
    # Each plotted field is a field of its channel's schema (a typo would plot nothing).
    for config in doc["configById"].values():
        for path in config.get("paths", []):
            topic, field = path["value"].split(".", 1)
            name = field.split("[", 1)[0]
            assert name in channels.CHANNELS[topic].schema["properties"], path["value"]
    angles = [p["value"] for p in doc["configById"]["Plot!angles"]["paths"]]
    assert angles == [f"/motors.q[{i}]" for i in range(8)]
    assert channels.CHANNELS[channels.BASE_POSE].schema_name == "foxglove.PoseInFrame"
    assert {"globalVariables", "userNodes", "playbackConfig"} <= set(doc)


def test_log_layout_prints_the_layout_as_json() -> None:
    result = CliRunner().invoke(app, ["log", "layout"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout) == layout()
