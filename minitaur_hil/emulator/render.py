"""Videos of episodes: the robot posed from what a step measured (base pose, motor angles), drawn by pybullet's
headless renderer with a camera that follows it, written as H.264 MP4 by ffmpeg (``imageio-ffmpeg``, the
``video`` extra).

A replay, not a simulation: every frame places the base where the mocap saw it and sets the motor joints to the
measured angles and each passive knee to the angle that closes its leg (:func:`knee_joint_angles`), so a video
of an episode log and one recorded while the episode ran (``walk --video``, ``evaluate --video``) are the same
frames. The ground is drawn flat (the log does not say which terrain the emulator had).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, Self

import numpy as np
from numpy.typing import NDArray

from minitaur_hil.robot.kinematics import knee_joint_angles

if TYPE_CHECKING:
    from minitaur_hil.logs.reader import LogFile


class StepRecord(Protocol):
    """What a video needs of a step (``control.records.StepRecord`` is one): the pose the loop used (None,
    or with ``tracked``, ``pos``, ``quat``) and the motors' readings (``q``)."""

    @property
    def pose(self) -> Any: ...

    @property
    def motors(self) -> Any: ...


__all__ = [
    "EpisodeRenderer",
    "RenderError",
    "RenderedVideo",
    "Still",
    "VideoTape",
    "default_workers",
    "episode_stills",
    "record_stills",
    "write_video",
]

FloatArray = NDArray[np.float64]
_MOTOR_DIRECTION = (-1.0, -1.0, -1.0, -1.0, 1.0, 1.0, 1.0, 1.0)  # the emulator's joint = direction · angle
_LEGS = ("front_left", "back_left", "front_right", "back_right")


class RenderError(Exception):
    """Nothing to render (no poses in a log), or the video writer is missing or failed."""


@dataclass(frozen=True, slots=True)
class Still:
    """One step to draw: the base pose (world, Z up; quaternion x, y, z, w) and the eight motor angles (rad)."""

    pos: FloatArray
    quat: FloatArray
    motor_q: FloatArray


@dataclass(frozen=True, slots=True)
class RenderedVideo:
    path: Path
    frames: int
    fps: float
    seconds: float  # wall time spent rendering and encoding


def episode_stills(log: LogFile) -> list[Still]:
    """The steps of an episode log: each ``/motors`` message with the ``/base_pose`` logged with it (the same
    log time; a step whose pose was not tracked keeps the last one).

    :raises RenderError: for a log with no tracked pose at all.
    """
    from minitaur_hil.logs import channels

    poses = {m.log_time_ns: m.data["pose"] for m in log.messages.get(channels.BASE_POSE, [])}
    if not poses:
        raise RenderError(
            f"{log.path}: no {channels.BASE_POSE} messages (no tracked mocap pose to place the robot)"
        )
    stills: list[Still] = []
    last: Still | None = None
    for message in log.messages.get(channels.MOTORS, []):
        pose = poses.get(message.log_time_ns)
        q = np.array([np.nan if v is None else float(v) for v in message.data["q"]], dtype=np.float64)
        if pose is not None:
            p, o = pose["position"], pose["orientation"]
            last = Still(np.array([p["x"], p["y"], p["z"]]), np.array([o["x"], o["y"], o["z"], o["w"]]), q)
        elif last is not None:
            last = Still(last.pos, last.quat, q)
        if last is not None:
            stills.append(last)
    return stills


def record_stills(records: Iterable[StepRecord]) -> Iterator[Still]:
    """The steps of a running episode, as the loop measured them (steps before the first tracked pose are left
    out, an untracked step keeps the last pose), the same as :func:`episode_stills` of its log."""
    last: Still | None = None
    for record in records:
        pose = record.pose
        if pose is not None and pose.tracked and np.all(np.isfinite(pose.pos)):
            last = Still(np.asarray(pose.pos, dtype=np.float64), np.asarray(pose.quat, dtype=np.float64),
                         np.asarray(record.motors.q, dtype=np.float64))  # fmt: skip
        elif last is not None:
            last = Still(last.pos, last.quat, np.asarray(record.motors.q, dtype=np.float64))
        if last is not None:
            yield last


class VideoTape:
    """A control-loop sink that keeps each step's still (pose and angles, a few hundred bytes) for a video
    written after the episodes (:func:`write_video`): rendering is far slower than the loop, never in it."""

    def __init__(self) -> None:
        self.records: list[StepRecord] = []

    def __call__(self, record: StepRecord) -> None:
        self.records.append(record)

    def stills(self) -> list[Still]:
        return list(record_stills(self.records))


class EpisodeRenderer:
    """A headless pybullet scene with the Minitaur in it, posed one still at a time. Close it (or use it as a
    context manager) to free the physics client."""

    def __init__(
        self, width: int = 480, height: int = 360, distance_m: float = 1.0, *, shadows: bool = False
    ) -> None:
        import pybullet as pb
        import pybullet_data

        if not (16 <= width <= 3840 and 16 <= height <= 2160) or width % 2 or height % 2:
            raise RenderError(
                f"frame size {width}x{height}: expected even sizes, 16..3840 by 16..2160 pixels"
            )
        self._pb = pb
        self.width, self.height, self.distance_m, self.shadows = width, height, distance_m, shadows
        self._client = pb.connect(pb.DIRECT)
        c = self._client
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        pb.loadURDF("plane.urdf", physicsClientId=c)
        self._robot = pb.loadURDF("quadruped/minitaur.urdf", [0.0, 0.0, 0.2], physicsClientId=c)
        names = {
            pb.getJointInfo(self._robot, j, physicsClientId=c)[1].decode(): j
            for j in range(pb.getNumJoints(self._robot, physicsClientId=c))
        }
        self._motors = [names[f"motor_{leg}{side}_joint"] for leg in _LEGS for side in "LR"]
        self._knees = [names[f"knee_{leg}{side}_link"] for leg in _LEGS for side in "LR"]
        self._projection = pb.computeProjectionMatrixFOV(
            fov=60.0, aspect=width / height, nearVal=0.05, farVal=20.0, physicsClientId=c
        )
        self._knee_last = np.zeros(8)

    def frame(self, still: Still) -> NDArray[np.uint8]:
        """The RGB image (height, width, 3) of the robot at ``still``, the camera following its base."""
        pb, c = self._pb, self._client
        pos = [float(v) for v in still.pos]
        pb.resetBasePositionAndOrientation(
            self._robot, pos, [float(v) for v in still.quat], physicsClientId=c
        )
        knees = knee_joint_angles(still.motor_q)
        knees = np.where(np.isfinite(knees), knees, self._knee_last)  # a leg left out keeps its last bend
        self._knee_last = knees
        for i, (motor, knee) in enumerate(zip(self._motors, self._knees, strict=True)):
            q = still.motor_q[i]
            if math.isfinite(q):
                pb.resetJointState(self._robot, motor, _MOTOR_DIRECTION[i] * float(q), physicsClientId=c)
            pb.resetJointState(self._robot, knee, float(knees[i]), physicsClientId=c)
        view = pb.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=[pos[0], pos[1], 0.12], distance=self.distance_m, yaw=40.0, pitch=-20.0,
            roll=0.0, upAxisIndex=2, physicsClientId=c,
        )  # fmt: skip
        _, _, rgba, _, _ = pb.getCameraImage(
            self.width, self.height, view, self._projection, renderer=pb.ER_TINY_RENDERER,
            shadow=int(self.shadows), physicsClientId=c,
        )  # fmt: skip
        image = np.asarray(rgba, dtype=np.uint8).reshape(self.height, self.width, 4)
        return np.ascontiguousarray(image[:, :, :3])

    def close(self) -> None:
        if self._client >= 0:
            try:
                self._pb.disconnect(physicsClientId=self._client)
            except self._pb.error:
                pass
            self._client = -1

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_WORKER: EpisodeRenderer | None = None  # a rendering process's own scene
_BATCH = 10  # stills per hand-over to a rendering process


def _start_worker(width: int, height: int, shadows: bool) -> None:
    global _WORKER
    _WORKER = EpisodeRenderer(width, height, shadows=shadows)


def _render_batch(batch: list[Still]) -> list[NDArray[np.uint8]]:
    assert _WORKER is not None, "a rendering process starts with its scene"
    return [_WORKER.frame(still) for still in batch]


def _frames(stills: Iterable[Still], width: int, height: int, shadows: bool, workers: int) -> Iterator[Any]:
    """The rendered frames in order, from ``workers`` processes (one scene each) or from this one."""
    if workers <= 1:
        with EpisodeRenderer(width, height, shadows=shadows) as renderer:
            for still in stills:
                yield renderer.frame(still)
        return
    import multiprocessing

    listed = list(stills)
    batches = [listed[i : i + _BATCH] for i in range(0, len(listed), _BATCH)]
    # spawn, not fork: the caller may hold threads (the live view) or a physics client of its own.
    context = multiprocessing.get_context("spawn")
    with context.Pool(workers, initializer=_start_worker, initargs=(width, height, shadows)) as pool:
        for frames in pool.imap(_render_batch, batches):
            yield from frames


def default_workers() -> int:
    """Rendering processes: one per core, at most 4 (the renderer is single-threaded CPU work)."""
    import os

    return max(1, min(4, os.cpu_count() or 1))


def write_video(
    stills: Iterable[Still],
    out: Path,
    *,
    fps: float = 50.0,
    width: int = 480,
    height: int = 360,
    shadows: bool = False,
    workers: int | None = None,
) -> RenderedVideo:
    """Render every still and encode them as an H.264 MP4 at ``fps`` (the policy rate: real time), the frames
    drawn by ``workers`` processes (default: one per core, at most 4) while ffmpeg encodes. The renderer is
    pybullet's CPU one, whose cost grows with the pixels drawn: 640x480 with shadows costs about 2.5 times
    480x360 without (scripts/bench_render.py).

    :raises RenderError: no stills, no ffmpeg (the ``video`` extra), or ffmpeg failed.
    """
    try:
        import imageio_ffmpeg
    except ImportError:
        raise RenderError(
            "videos need ffmpeg: pip install 'minitaur-hil[video]' (or imageio-ffmpeg)"
        ) from None
    if not (16 <= width <= 3840 and 16 <= height <= 2160) or width % 2 or height % 2:
        raise RenderError(f"frame size {width}x{height}: expected even sizes, 16..3840 by 16..2160 pixels")
    start = time.perf_counter()
    frames = 0
    out.parent.mkdir(parents=True, exist_ok=True)
    writer: Any = None
    try:
        for image in _frames(
            stills, width, height, shadows, default_workers() if workers is None else workers
        ):
            if writer is None:
                writer = imageio_ffmpeg.write_frames(
                    str(out), (width, height), fps=fps, codec="libx264", pix_fmt_out="yuv420p",
                    macro_block_size=2, quality=7, ffmpeg_log_level="error",
                )  # fmt: skip
                writer.send(None)  # start the generator
            writer.send(image)
            frames += 1
    except (OSError, RuntimeError) as exc:
        raise RenderError(f"cannot write {out}: {exc}") from None
    finally:
        if writer is not None:
            writer.close()
    if frames == 0:
        raise RenderError("nothing to render: no step had a tracked pose")
    return RenderedVideo(out, frames, fps, time.perf_counter() - start)
