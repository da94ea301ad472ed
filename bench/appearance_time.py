"""Time the texture bake on ``--views`` training frames at 2048² (the issue's "< 90 s for 100 training frames").

Runs, in this process, everything :func:`core.export.appearance.texture_avatar` does after loading
the avatar: decimating its canonical mesh, the xatlas unwrap, reading and decoding the frames,
skinning the mesh into each frame's pose, the per-frame gather, the light and the blend, and the
unseen fill; it saves nothing. A ``fast`` avatar has fewer than 100 training frames, so the views
are ``--views`` recording frames (evenly spread over those not kept out by the bench, frame ≢ 0 mod
``--keep-out``) posed by the pose tracker (the capture's ``.poses.npz``): distinct frames that cost
the bake what fitted ones do. Prints per stage the wall and CPU seconds (``time.process_time``: all
threads of this process), the peak RSS and the load average before and after (wall seconds on a
loaded machine are not its quiet time; CPU seconds are closer to it).

    OMP_NUM_THREADS=1 .venv/bin/python bench/appearance_time.py --subject trousers --views 100
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def tracked_views(avatar, mesh, recording: Path, frames: np.ndarray) -> Iterator:
    """:class:`core.export.appearance.FrameView` of each recording frame in ``frames``: its colour image and
    the textured mesh skinned into the pose tracker's pose of that frame (depth-camera frame)."""
    from core.export.appearance import posed_views
    from core.tracking.pose_init import PoseTrack, poses_path

    track = PoseTrack.load(poses_path(recording))
    row_of = {int(index): row for row, index in enumerate(track.frame_indices)}
    rows = [row_of[int(index)] for index in frames]
    return posed_views(avatar, mesh, recording, frames, track.poses[rows], track.trans[rows])


def chosen_frames(recording: Path, views: int, keep_out: int) -> np.ndarray:
    """``views`` tracked recording frames, evenly spread over those not kept out."""
    from core.tracking.pose_init import PoseTrack, poses_path

    track = PoseTrack.load(poses_path(recording))
    candidates = np.array([int(i) for i, ok in zip(track.frame_indices, track.valid) if ok and int(i) % keep_out])
    if len(candidates) < views:
        raise SystemExit(f"{recording} has {len(candidates)} tracked frames that are not kept out, not {views}.")
    return candidates[np.linspace(0, len(candidates) - 1, views).round().astype(int)]


class Clock:
    """Wall and CPU seconds of this process per named stage."""

    def __init__(self) -> None:
        self.stages: list[tuple[str, float, float]] = []
        self._wall, self._cpu = time.perf_counter(), time.process_time()

    def lap(self, name: str) -> None:
        wall, cpu = time.perf_counter(), time.process_time()
        self.stages.append((name, wall - self._wall, cpu - self._cpu))
        self._wall, self._cpu = wall, cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--subject", default="trousers")
    parser.add_argument("--frames", type=int, default=300, help="frames of the bench capture")
    parser.add_argument("--preset", default="fast")
    parser.add_argument("--views", type=int, default=100)
    parser.add_argument("--keep-out", type=int, default=10)
    parser.add_argument("--size", type=int, default=2048)
    parser.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "pina-studio" / "appearance_bench")
    args = parser.parse_args()
    import trimesh

    from app.commands.common import load_avatar
    from core.export.appearance import AppearanceConfig, bake_texture, simplified, unwrap

    folder = args.cache / f"{args.subject}_{args.frames}"
    recording, avatar_dir = folder / "capture.mkv", folder / f"avatar_{args.preset}"
    if not (avatar_dir / "avatar.pt").is_file():
        raise SystemExit(f"no avatar in {avatar_dir}: run bench/appearance_bench.py --subjects {args.subject} first.")
    avatar = load_avatar(avatar_dir, "cpu")
    frames = chosen_frames(recording, args.views, args.keep_out)
    config = AppearanceConfig(texture_size=args.size, max_frames=args.views)
    load_before = os.getloadavg()
    clock = Clock()
    shape = trimesh.load(avatar_dir / "canonical.ply", process=False)
    vertices, faces = simplified(np.asarray(shape.vertices), np.asarray(shape.faces), config.atlas_faces)
    clock.lap("read and decimate the canonical mesh")
    mesh = unwrap(vertices, faces, config.bake_size)
    clock.lap("xatlas unwrap")
    from capture.source import open_recording

    with open_recording(recording) as reader:
        calibration = reader.calibration
    result = bake_texture(mesh, tracked_views(avatar, mesh, recording, frames), calibration, len(frames), config)
    clock.lap(f"{len(frames)} frames (read, skin, gather), light, blend, fill")
    assert result is not None
    print(f"{args.subject}: {len(frames)} views at {args.size}² (gathered at {config.bake_size}²), "
          f"{len(faces)} triangles; load average before {load_before[0]:.1f}, after {os.getloadavg()[0]:.1f} "
          f"on {os.cpu_count()} CPUs")
    for name, wall, cpu in clock.stages:
        print(f"  {name:<55} wall {wall:7.1f} s   CPU {cpu:7.1f} s")
    total_wall, total_cpu = sum(s[1] for s in clock.stages), sum(s[2] for s in clock.stages)
    print(f"  {'the bake':<55} wall {total_wall:7.1f} s   CPU {total_cpu:7.1f} s   "
          f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
