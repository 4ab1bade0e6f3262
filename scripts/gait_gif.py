"""A short GIF and a still of a policy's gait for the README: one evaluation episode in the built-in emulator
(as `evaluate --deterministic-start` runs it), replayed as `render` does, every ``--every``-th step from
``--start-s`` for ``--seconds``.

    python scripts/gait_gif.py runs/NAME/policy/latest.npz --out docs/figures/gait.gif --still docs/figures/gait.png
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("policy", type=Path)
    parser.add_argument("--out", type=Path, required=True, help="the GIF")
    parser.add_argument("--still", type=Path, help="also one frame as PNG")
    parser.add_argument("--start-s", type=float, default=4.0)
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--every", type=int, default=2, help="keep every n-th 50 Hz step")
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    args = parser.parse_args()

    import imageio.v3 as iio

    from minitaur_hil.config import load_robot_config
    from minitaur_hil.control.evaluation import evaluate_policies
    from minitaur_hil.emulator.render import EpisodeRenderer, VideoTape

    config = load_robot_config(None)
    tape = VideoTape()
    (report,) = evaluate_policies(config, [("gait", None, args.policy)], 1, auto_reset=True, say=lambda _: None,
                                  live=tape, emulator_options={"start_jitter_rad": 0.0})  # fmt: skip
    stills = tape.stills()
    first, count = round(args.start_s * 50), round(args.seconds * 50)
    chosen = stills[first : first + count : args.every]
    with EpisodeRenderer(args.width, args.height, distance_m=0.9) as renderer:
        frames = [renderer.frame(still) for still in chosen]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(args.out, frames, duration=1000 * args.every / 50, loop=0)
    if args.still is not None:
        iio.imwrite(args.still, frames[len(frames) // 2])
    print(f"{args.out}: {len(frames)} frames; the episode: {report.mean('upright_speed_m_s'):.3f} m/s upright, "
          f"end {report.end_reasons}")  # fmt: skip


if __name__ == "__main__":
    main()
