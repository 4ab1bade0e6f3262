"""Benchmark: how long `minitaur-hil render` takes for a 10 s episode (500 steps at 50 Hz), per frame size.

Uses an episode log given with ``--log`` (e.g. ``runs/NAME/episodes/000120.mcap``), or else logs a 500-step
scripted trot in the built-in emulator first. Renders it ``--reps`` times per setting (rendering and H.264
encoding, as the command does) and prints the median wall time, frames per second and the ratio against one
process at the default size, measured in the same run.

    python scripts/bench_render.py --reps 3
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

# (width, height, shadows, rendering processes); the first is the baseline of the ratios.
SETTINGS = (
    (480, 360, False, 1),
    (480, 360, False, 2),
    (640, 480, False, 2),
    (640, 480, True, 2),
    (320, 240, False, 2),
)


def trot_log(directory: Path) -> Path:
    from minitaur_hil.config import load_robot_config
    from minitaur_hil.control.evaluation import run_policies
    from minitaur_hil.control.opened_robot import open_robot
    from minitaur_hil.control.records import StepRecord
    from minitaur_hil.logs.recorder import EpisodeRecorder
    from minitaur_hil.robot.gaits import OpenLoopTrot

    config = load_robot_config(None)
    recorder = EpisodeRecorder(directory, {}, {"config_hash": "bench"}, fsync=False)
    recorder.start_episode(0, t_ns=1)

    def sink(record: StepRecord) -> None:
        for topic, message in record.to_messages().items():
            recorder.log(topic, 2 + 20_000_000 * record.step, message)

    with open_robot(config) as session:
        run_policies(config, [("trot", None, OpenLoopTrot())], 1, auto_reset=True, say=lambda _: None,
                     session=session, live=sink)  # fmt: skip
    recorder.end_episode({}, t_ns=10**12)
    recorder.close()
    return directory / "000000.mcap"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--log", type=Path, help="an episode log (default: a 500-step trot logged first)")
    parser.add_argument("--reps", type=int, default=3)
    args = parser.parse_args()
    from minitaur_hil.emulator.render import episode_stills, write_video
    from minitaur_hil.logs import channels
    from minitaur_hil.logs.reader import read_episode

    with tempfile.TemporaryDirectory() as tmp:
        log = args.log or trot_log(Path(tmp))
        stills = episode_stills(read_episode(log, topics=[channels.MOTORS, channels.BASE_POSE]))
        print(f"{log}: {len(stills)} steps ({len(stills) / 50:.1f} s at 50 Hz)")
        times: dict[tuple[int, int, bool, int], list[float]] = {s: [] for s in SETTINGS}
        for rep in range(args.reps):
            for width, height, shadows, workers in SETTINGS:
                video = write_video(stills, Path(tmp) / "bench.mp4", width=width, height=height, shadows=shadows,
                                    workers=workers)  # fmt: skip
                times[(width, height, shadows, workers)].append(video.seconds)
                print(
                    f"rep {rep + 1} {width}x{height} shadows={shadows} processes={workers}: {video.seconds:.1f} s"
                )
    base = statistics.median(times[SETTINGS[0]])
    print(f"\nmedian of {args.reps}, {len(stills)} frames:")
    print("| frame size | shadows | processes | render + encode | frames/s | against the first |")
    print("|---|---|---|---|---|---|")
    for (width, height, shadows, workers), values in times.items():
        median = statistics.median(values)
        print(f"| {width}x{height} | {'yes' if shadows else 'no'} | {workers} | {median:.1f} s | "
              f"{len(stills) / median:.1f} | {median / base:.2f}× |")  # fmt: skip


if __name__ == "__main__":
    main()
