"""Speed of the synthetic RGB-D source: seconds per frame, one core and all cores.

Run: ``.venv/bin/python bench/synthetic_bench.py [--frames N]``. Prints the Anny build
time (warm once ``~/.cache/anny`` exists), the time per posed Anny mesh, and the render
time per frame for depth only and for depth + 720p colour, with the raycaster and torch
on one thread and on all cores. Target: well under 0.2 s per frame (depth + colour) on
one core.
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from capture.synthetic import AnnyTurnSubject, SyntheticSource


def _seconds_per_frame(source: SyntheticSource, frames: int) -> float:
    source.frame(0)  # warm-up: first casts allocate
    start = time.perf_counter()
    for index in range(frames):
        source.frame(index % len(source))
    return (time.perf_counter() - start) / frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=30, help="frames to render per configuration")
    args = parser.parse_args()

    start = time.perf_counter()
    subject = AnnyTurnSubject(num_frames=max(args.frames, 2))
    print(f"Anny subject built in {time.perf_counter() - start:.2f} s (model + rest shape)")
    start = time.perf_counter()
    for index in range(len(subject)):
        subject.mesh(index)
    print(f"posed Anny mesh: {1000 * (time.perf_counter() - start) / len(subject):.1f} ms per frame")

    cores = os.cpu_count() or 1
    for threads in (1, cores):
        torch.set_num_threads(threads)
        for render_color in (False, True):
            source = SyntheticSource(subject, render_color=render_color, num_threads=threads)
            seconds = _seconds_per_frame(source, args.frames)
            what = "depth + colour" if render_color else "depth only    "
            print(f"{what} 640x576 / 1280x720, {threads} thread(s): {seconds:.3f} s per frame "
                  f"({1 / seconds:.1f} frames/s)")


if __name__ == "__main__":
    main()
