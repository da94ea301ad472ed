"""Speed of the synthetic subjects and source, and the benchmark capture.

Run: ``.venv/bin/python bench/synthetic_bench.py [--frames N] [--subjects body skirt top trousers]
[--png DIR] [--capture OUT.mkv --capture-subject skirt --capture-frames 300]``.

Per subject (on the ``routine`` motion: a 360° turn while moving arms and legs) it prints
the subject's set-up time (template from the disk cache, or built: marching cubes at 256),
the mesh size, the time per posed mesh and the render time per frame, depth only and
depth + 720p colour, with the raycaster on one thread and on all cores. ``--png`` writes a
clean colour render of frames 0, N/3 and 2N/3 of each subject. ``--capture`` writes the
benchmark capture (``.mkv`` + ``_gt/`` ground truth) with :func:`write_synthetic_capture`.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch

from capture.subjects import BodySubject, capture_routine_motion, garments_for
from capture.synthetic import SensorNoise, SyntheticSource, write_synthetic_capture


def _seconds_per_frame(source: SyntheticSource, frames: int) -> float:
    source.frame(0)  # warm-up: first casts allocate
    start = time.perf_counter()
    for index in range(frames):
        source.frame(index % len(source))
    return (time.perf_counter() - start) / frames


def _bench_subject(name: str, frames: int, png: Path | None) -> None:
    motion = capture_routine_motion()
    start = time.perf_counter()
    subject = BodySubject(motion, garments=garments_for(name))
    setup = time.perf_counter() - start
    template = subject.template
    print(f"{name:9s} set-up {setup:5.2f} s, {len(template.vertices)} vertices, {len(template.faces)} faces")
    start = time.perf_counter()
    for index in range(frames):
        subject.mesh(index * 7 % len(subject))
    print(f"{'':9s} posed mesh: {1000 * (time.perf_counter() - start) / frames:.1f} ms per frame")
    cores = os.cpu_count() or 1
    for threads in (1, cores):
        torch.set_num_threads(threads)
        for render_color in (False, True):
            source = SyntheticSource(subject, render_color=render_color, num_threads=threads)
            seconds = _seconds_per_frame(source, frames)
            what = "depth + colour" if render_color else "depth only    "
            print(f"{'':9s} {what}, {threads} thread(s): {seconds:.3f} s per frame ({1 / seconds:.1f} frames/s)")
    if png is not None:
        import cv2

        clean = SyntheticSource(subject, noise=SensorNoise.none())
        for index in (0, len(subject) // 3, 2 * len(subject) // 3):
            cv2.imwrite(str(png / f"{name}_{index:03d}.png"), cv2.cvtColor(clean.frame(index).color, cv2.COLOR_RGB2BGR))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=20, help="frames to time per configuration")
    parser.add_argument("--subjects", nargs="+", default=["body", "skirt", "top", "trousers"])
    parser.add_argument("--png", type=Path, help="folder for clean colour renders of each subject")
    parser.add_argument("--capture", type=Path, help="write the benchmark capture to this .mkv")
    parser.add_argument("--capture-subject", default="skirt")
    parser.add_argument("--capture-frames", type=int, default=300)
    args = parser.parse_args()
    if args.png is not None:
        args.png.mkdir(parents=True, exist_ok=True)
    for name in args.subjects:
        _bench_subject(name, args.frames, args.png)
    if args.capture is not None:
        torch.set_num_threads(os.cpu_count() or 1)
        start = time.perf_counter()
        summary = write_synthetic_capture(args.capture, args.capture_subject, "routine",
                                          num_frames=args.capture_frames)
        seconds = time.perf_counter() - start
        sizes = [path.stat().st_size for path in summary.ground_truth.iterdir()]
        print(f"capture {summary.path}: {summary.frames} frames in {seconds:.1f} s "
              f"({seconds / summary.frames:.3f} s per frame); ground truth {summary.ground_truth} "
              f"{np.sum(sizes) / 1e6:.0f} MB, recording {summary.path.stat().st_size / 1e6:.0f} MB")


if __name__ == "__main__":
    main()
