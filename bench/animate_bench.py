"""Animation speed and the paper's animation protocol.

Prints, for a fitted avatar (``--avatar DIR``):

- fast mode: frames/s of the rig (canonical mesh at ``--rig-resolution``) skinned per frame,
  normals included, over a shipped motion;
- exact mode: seconds per frame of :meth:`core.avatar.Avatar.posed_mesh` at each
  ``--exact-resolutions`` (a few frames each), with the grid points it evaluated;
- with ``--subject NAME`` (the synthetic subject the avatar was fitted from, e.g. skirt):
  IoU, Chamfer-L2 (cm) and NC of the avatar driven by held-out shipped motions against
  the ground-truth clothed subject posed by the same motion (:class:`capture.subjects.BodySubject`),
  of Anny's average build or, with ``--phenotype``, the build the fit benchmark's capture had.

Alignment: both are posed in the motion's canonical y-up frame, but the subject stands its
first frame's soles on y = 0 and its body comes from its own phenotype, while the avatar's
skeleton is its fitted body's. Each frame, the avatar's mesh is translated so that its
pelvis joint lands on the ground-truth body's pelvis joint (no rotation, no scaling).

Each run writes its figures to ``bench/results/animate_bench-<tag>.json`` (:mod:`result_file`;
``--tag``, ``--no-results``).

Example: ``python bench/animate_bench.py --avatar /tmp/fitdbg/av_gt --subject skirt``
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from core.animate import animate
from core.avatar import Avatar
from core.body import BodyModel
from core.metrics import average, evaluate
from core.motion import load_motion
from core.rig import rig_avatar
from fit_bench import phenotype_item
from result_file import add_arguments, write_result

HELD_OUT = ("arm_raises", "squat", "walk_in_place")


def fast_fps(avatar: Avatar, rig, motion_name: str) -> float:
    """Frames per second of fast mode over the whole motion (the first frame warms up)."""
    motion = load_motion(motion_name)
    frames = animate(avatar, motion, "fast", rig=rig)
    next(frames)
    start = time.perf_counter()
    count = sum(1 for _ in frames)
    return count / (time.perf_counter() - start)


def exact_seconds(avatar: Avatar, rig, motion_name: str, resolution: int, count: int) -> tuple[float, int]:
    """Mean seconds per exact frame over ``count`` evenly spaced frames, and mean evaluations."""
    motion = load_motion(motion_name)
    chosen = np.linspace(0, motion.num_frames - 1, count).round().astype(int)
    times, evaluations = [], []
    for k in chosen:
        start = time.perf_counter()
        mesh = avatar.posed_mesh(torch.tensor(motion.poses[k]).float(), torch.tensor(motion.trans[k]).float(),
                                 resolution, rig=rig)
        times.append(time.perf_counter() - start)
        evaluations.append(mesh.metadata["mise"].evaluations)
    return float(np.mean(times)), int(np.mean(evaluations))


def protocol(avatar: Avatar, rig, subject: str, mode: str, resolution: int, frames: int,
             phenotype: dict[str, float] | None = None) -> dict[str, dict[str, float]]:
    """IoU / Chamfer / NC against the ground-truth subject (Anny's average body or ``phenotype``,
    as the capture the avatar was fitted from) for each held-out motion, printed; returns them
    by motion (and ``"all"``)."""
    from capture.subjects import BodySubject, garments_for

    all_metrics, by_motion = [], {}
    for name in HELD_OUT:
        truth = BodySubject(name, phenotype or None, garments=garments_for(subject))
        motion = truth.motion
        chosen = set(np.linspace(0, motion.num_frames - 1, frames).round().astype(int).tolist())
        bind_pelvis = avatar.model.bind_joints[0].cpu().numpy()
        metrics = []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            picked = motion_subset(motion, sorted(chosen))
            for frame, k in zip(animate(avatar, picked, mode, resolution, rig=rig), sorted(chosen)):
                ours_pelvis = picked.trans[frame.index] + bind_pelvis
                vertices = frame.vertices + (truth.joints[k, 0] - ours_pelvis)
                gt = truth.canonical_vertices(k)
                metrics.append(evaluate((vertices, frame.faces), (gt, truth.template.faces)))
        mean = average(metrics)
        by_motion[name] = figures(mean, len(metrics))
        all_metrics += metrics
        print(f"  {name:<14} {mode} {resolution}³, {len(metrics)} frames: {mean.summary()}")
    mean = average(all_metrics)
    print(f"  all held-out   {mode}: {mean.summary()}   (targets: IoU ≥ 0.93, Chamfer ≤ 0.8 cm, NC ≥ 0.90)")
    by_motion["all"] = figures(mean, len(all_metrics))
    return by_motion


def figures(metrics, frames: int) -> dict[str, float]:
    """A mean of :func:`core.metrics.evaluate` results by name, for the result file."""
    return {"iou": round(metrics.iou, 4), "chamfer_l2_cm": round(metrics.chamfer_l2_cm, 3),
            "nc": round(metrics.normal_consistency, 4), "volume_ratio": round(metrics.volume_ratio, 4),
            "frames": frames}


def motion_subset(motion, indices: list[int]):
    """The motion's frames at ``indices`` (same fps and name)."""
    from core.motion import Motion

    return Motion(motion.poses[indices], motion.trans[indices], motion.fps, motion.name)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--avatar", required=True)
    parser.add_argument("--subject", default=None, help="synthetic subject the avatar was fitted from (e.g. skirt)")
    parser.add_argument("--rig-resolution", type=int, default=128)
    parser.add_argument("--exact-resolutions", type=int, nargs="+", default=[128, 256])
    parser.add_argument("--exact-frames", type=int, default=3)
    parser.add_argument("--protocol-frames", type=int, default=5, help="frames per held-out motion")
    parser.add_argument("--protocol-resolution", type=int, default=128)
    parser.add_argument("--phenotype", nargs="+", default=[], type=phenotype_item, metavar="NAME=VALUE",
                        help="the subject's build, as the fit benchmark's --phenotype rendered its capture")
    parser.add_argument("--threads", type=int, default=1)
    add_arguments(parser)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    avatar = Avatar.load(args.avatar, BodyModel.load())
    avatar.config.threads = args.threads
    start = time.perf_counter()
    rig = rig_avatar(avatar, args.rig_resolution)
    print(f"rig at {args.rig_resolution}³: {rig.num_vertices} vertices, built in {time.perf_counter() - start:.1f} s")
    start = time.perf_counter()
    field = avatar.guide_field(rig)
    print(f"exact mode's guide: {len(field.samples)} canonical samples, built in {time.perf_counter() - start:.1f} s "
          "(once per rig)")
    fps = fast_fps(avatar, rig, "walk_in_place")
    print(f"fast:  {fps:.1f} frames/s ({rig.num_vertices} vertices, normals included)")
    results: dict = {"avatar": Path(args.avatar).name, "subject": args.subject, "rig_resolution": args.rig_resolution,
                     "rig_vertices": rig.num_vertices, "fast_fps": round(fps, 2), "exact_s_per_frame": {}}
    for resolution in args.exact_resolutions:
        seconds, evaluations = exact_seconds(avatar, rig, "walk_in_place", resolution, args.exact_frames)
        print(f"exact: {seconds:.2f} s/frame at {resolution}³ ({evaluations} posed SDF points per frame)")
        results["exact_s_per_frame"][str(resolution)] = round(seconds, 3)
    if args.subject:
        print(f"animation protocol, subject {args.subject!r}, held-out motions {', '.join(HELD_OUT)} "
              "(pelvis-aligned):")
        results["protocol_resolution"] = args.protocol_resolution
        for mode in ("fast", "exact"):
            results[f"protocol_{mode}"] = protocol(avatar, rig, args.subject, mode, args.protocol_resolution,
                                                   args.protocol_frames, dict(args.phenotype))
    if not args.no_results:
        write_result("animate_bench", args.tag or f"{Path(args.avatar).name}", results)


if __name__ == "__main__":
    main()
