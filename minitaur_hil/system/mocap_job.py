"""`minitaur-hil mocap stream`: the mocap job. Reads NatNet or Vicon, puts every pose of the robot's body on
the common clock and pushes it to the learner, which keeps them for episodes recorded without mocap."""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np

from minitaur_hil.mocap.sample import MocapSample
from minitaur_hil.mocap.urls import open_source
from minitaur_hil.system.clock import monotonic_to_common
from minitaur_hil.system.keys import CurveKeys
from minitaur_hil.system.zmq_clients import PosePublisher


def pose_message(sample: MocapSample, body_key: str) -> dict[str, object]:
    return {
        "body_key": body_key,  # the robot file's mocap.body this stream is for
        "t": monotonic_to_common(sample.t_local),
        "t_mocap": sample.t_mocap if sample.t_mocap is not None else float("nan"),
        "frame": sample.frame,
        "body": sample.body_id,
        "pos": np.asarray(sample.pos, dtype=np.float64),
        "quat": np.asarray(sample.quat, dtype=np.float64),
        "tracked": bool(sample.tracked and sample.valid),
    }


def stream_mocap(
    source_url: str,
    body: str,
    endpoint: str,
    keys: CurveKeys | None = None,
    stop: threading.Event | None = None,
    max_poses: int | None = None,
    on_pose: Callable[[dict[str, object]], None] | None = None,
) -> int:
    """Stream until ``stop`` is set (or ``max_poses`` were sent); returns the number of poses sent."""
    stop = stop or threading.Event()
    wanted: str | int = int(body) if body.isdigit() else body
    publisher = PosePublisher(endpoint, keys)
    sent = 0
    try:
        with open_source(source_url) as source:
            while not stop.is_set():
                source.wait_for_sample(0.1)
                for sample in source.drain():
                    if wanted not in (sample.body_id, sample.name):
                        continue
                    message = pose_message(sample, body)
                    publisher.publish(message)
                    sent += 1
                    if on_pose is not None:
                        on_pose(message)
                    if max_poses is not None and sent >= max_poses:
                        return sent
    finally:
        publisher.close()
    return sent
