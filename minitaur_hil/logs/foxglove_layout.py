"""A Foxglove layout for the episode logs: import it once (Layouts → Import from file), then open any
``episodes/NNNNNN.mcap`` with it. ``minitaur-hil log layout > minitaur.json`` writes it.

Panels: the 3D view of the whole robot (``/robot_scene``, Foxglove's SceneUpdate: chassis, legs, toes from the
measured joint angles) and its base pose (``/base_pose``, PoseInFrame, drawn as an arrow), plots of the
motor angles and torques (the eight motors, in motor order), IMU roll and pitch, the mocap position, the reward,
the safety events as state transitions, and the episode markers.

The layout is built here from the log's channel constants, so a renamed topic cannot leave it stale.
"""

from __future__ import annotations

from typing import Any

from minitaur_hil.logs import channels

__all__ = ["layout", "layout_topics"]

MOTOR_NAMES = ("FL-L", "FL-R", "BL-L", "BL-R", "FR-L", "FR-R", "BR-L", "BR-R")


def _plot(title: str, paths: list[tuple[str, str]]) -> dict[str, Any]:
    return {
        "title": title,
        "paths": [
            {"value": value, "label": label, "enabled": True, "timestampMethod": "receiveTime"}
            for value, label in paths
        ],
        "showLegend": True,
        "legendDisplay": "floating",
        "showXAxisLabels": True,
        "showYAxisLabels": True,
        "isSynced": True,
        "xAxisVal": "timestamp",
    }


def _split(direction: str, first: Any, second: Any, percent: float = 50.0) -> dict[str, Any]:
    return {"direction": direction, "first": first, "second": second, "splitPercentage": percent}


def layout() -> dict[str, Any]:
    """The layout document (Foxglove's layout JSON: panel configs by id, the mosaic that places them)."""
    motors = [(f"{channels.MOTORS}.q[{i}]", name) for i, name in enumerate(MOTOR_NAMES)]
    torques = [(f"{channels.MOTORS}.tau[{i}]", name) for i, name in enumerate(MOTOR_NAMES)]
    configs: dict[str, Any] = {
        "3D!base": {
            "followTf": channels.BASE_FRAME,  # /tf: the camera travels with the robot, not its heading
            "followMode": "follow-position",
            "topics": {
                channels.ROBOT_SCENE: {"visible": True},
                channels.BASE_POSE: {"visible": True, "type": "arrow"},
            },
            "cameraState": {"distance": 1.6, "perspective": True, "phi": 60.0, "thetaOffset": 45.0},
        },
        "Plot!angles": _plot("Motor angles (rad)", motors),
        "Plot!torques": _plot("Motor torques (N·m)", torques),
        "Plot!imu": _plot(
            "IMU roll and pitch (rad)", [(f"{channels.IMU}.roll", "roll"), (f"{channels.IMU}.pitch", "pitch")]
        ),
        "Plot!mocap": _plot(
            "Mocap base position (m)", [(f"{channels.MOCAP}.pos[{i}]", axis) for i, axis in enumerate("xyz")]
        ),
        "Plot!reward": _plot("Reward per step", [(f"{channels.REWARD}.reward", "reward")]),
        "StateTransitions!safety": {
            "paths": [{"value": f"{channels.SAFETY}.reason", "timestampMethod": "receiveTime"}],
            "isSynced": True,
        },
        "RawMessages!episode": {"topicPath": channels.EPISODE, "expansion": "all"},
    }
    mosaic = _split(
        "row",
        _split(
            "column", "3D!base", _split("column", "StateTransitions!safety", "RawMessages!episode", 50), 60
        ),
        _split(
            "column",
            _split("row", "Plot!angles", "Plot!torques"),
            _split("row", _split("column", "Plot!imu", "Plot!mocap"), "Plot!reward"),
        ),
        40,
    )
    return {
        "configById": configs,
        "layout": mosaic,
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1.0},
    }


def layout_topics(document: dict[str, Any]) -> set[str]:
    """Every topic a layout document refers to (its message paths' topics and its panels' topics)."""
    found: set[str] = set()
    for config in document["configById"].values():
        for path in config.get("paths", []):
            found.add(path["value"].split(".", 1)[0])
        found.update(config.get("topics", {}))
        if "topicPath" in config:
            found.add(config["topicPath"])
    return found
