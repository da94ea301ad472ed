"""Animation speed and the paper's animation protocol.

Prints, for a fitted avatar (``--avatar DIR``):

- fast mode: frames/s of the rig (canonical mesh at ``--rig-resolution``) skinned per frame,
  normals included, over a shipped motion;
- exact mode: seconds per frame of :meth:`core.avatar.avatar.Avatar.posed_mesh` at each
  ``--exact-resolutions`` (a few frames each), with the grid points it evaluated;
- with ``--subject NAME`` (the synthetic subject the avatar was fitted from, e.g. skirt):
  IoU, Chamfer-L2 (cm) and NC of the avatar driven by held-out shipped motions against
  the ground-truth clothed subject posed by the same motion (:class:`capture.subjects.BodySubject`),
  of Anny's average build or, with ``--phenotype``, the build the fit benchmark's capture had;
  means over the first three motions (as measured before the other three were shipped) and
  over all six; and the tear (:func:`core.model.loose.tear_cm`: the largest gap, cm, that the mode's
  skinning opens between neighbouring vertices of the rig's loose part, on every frame of
  each motion; fast: the rig's top-4 weights, exact: the full learned field at the same
  canonical points, which is how the exact surface's points move); and whether each mesh
  is closed and manifold (:func:`core.mesh.meshing.check_closed`).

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
from fit_bench import phenotype_item
from result_file import add_arguments, write_result

from core.avatar.avatar import Avatar
from core.avatar.drape import drape, garment_drape, hang_arms
from core.avatar.rig import pose_transforms, rig_avatar, skin
from core.body.body import BodyModel, linear_blend_skinning
from core.export.animate import animate
from core.mesh.meshing import check_closed
from core.mesh.metrics import average, evaluate
from core.model.loose import loose_edges, tear_cm
from core.motion.motion import load_motion

HELD_OUT = ("arm_raises", "squat", "walk_in_place", "stride", "high_knee", "sit")
FIRST_THREE = 3  # the held-out motions measured before stride, high_knee and sit were shipped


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
    as the capture the avatar was fitted from) for each held-out motion, with the tear and the
    count of meshes that are not closed, printed; returns them by motion (and ``"first_three"``,
    ``"all"``)."""
    from capture.subjects import BodySubject, garments_for

    all_metrics, by_motion, open_meshes, total_meshes = [], {}, 0, 0
    edges = loose_edges(rig.vertices, rig.faces, avatar.model.body.vertices.cpu().numpy(),
                        avatar.model.body.weights.cpu().numpy())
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
                open_meshes += not check_closed(frame.vertices, frame.faces).closed
                total_meshes += 1
        all_metrics.append(metrics)
        tear = motion_tear(avatar, rig, motion, edges, mode)
        by_motion[name] = {**figures(average(metrics), len(metrics)), "tear_cm": round(tear, 2)}
        print(f"  {name:<14} {mode} {resolution}³, {len(metrics)} frames: {average(metrics).summary()}  "
              f"tear {tear:.1f} cm")
    first = [m for metrics in all_metrics[:FIRST_THREE] for m in metrics]
    every = [m for metrics in all_metrics for m in metrics]
    print(f"  first three    {mode}: {average(first).summary()}")
    print(f"  all held-out   {mode}: {average(every).summary()}   "
          f"(targets: IoU ≥ 0.90, Chamfer ≤ 1.0 cm, NC ≥ 0.90, tear < 2 cm); "
          f"{open_meshes} of {total_meshes} meshes not closed")
    by_motion["first_three"] = figures(average(first), len(first))
    by_motion["all"] = {**figures(average(every), len(every)), "open_meshes": open_meshes, "meshes": total_meshes}
    return by_motion


def figures(metrics, frames: int) -> dict[str, float]:
    """A mean of :func:`core.mesh.metrics.evaluate` results by name, for the result file."""
    return {"iou": round(metrics.iou, 4), "chamfer_l2_cm": round(metrics.chamfer_l2_cm, 3),
            "nc": round(metrics.normal_consistency, 4), "volume_ratio": round(metrics.volume_ratio, 4),
            "frames": frames}


def motion_tear(avatar: Avatar, rig, motion, edges: np.ndarray, mode: str) -> float:
    """The largest tear (cm, :func:`core.model.loose.tear_cm`) over every frame of ``motion``: the rig's
    vertices skinned by its top-4 weights (fast) or by the full learned field with the arms' share
    hung (exact), then draped (:mod:`core.avatar.drape`), as each mode moves them."""
    transforms = pose_transforms(avatar, motion.poses, motion.trans)
    if mode == "fast":
        posed = drape(garment_drape(avatar, rig.vertices), skin(rig, transforms), transforms)
    else:
        with torch.no_grad():
            points = torch.as_tensor(rig.vertices, device=avatar.device)
            weights = avatar.model.skinning(points)
            garment = garment_drape(avatar, rig.vertices)
            hung = hang_arms(weights, garment.arms)
            posed = drape(garment, linear_blend_skinning(points[None], hung, transforms), transforms)
    posed = posed.cpu().numpy()
    return max(tear_cm(rig.vertices, frame, edges) for frame in posed)


def motion_subset(motion, indices: list[int]):
    """The motion's frames at ``indices`` (same fps and name)."""
    from core.motion.motion import Motion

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
    parser.add_argument("--protocol-only", action="store_true", help="skip the speed figures")
    parser.add_argument("--modes", nargs="+", default=["fast", "exact"], choices=["fast", "exact"])
    add_arguments(parser)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    avatar = Avatar.load(args.avatar, BodyModel.load())
    avatar.config.threads = args.threads
    start = time.perf_counter()
    rig = rig_avatar(avatar, args.rig_resolution)
    print(f"rig at {args.rig_resolution}³: {rig.num_vertices} vertices, built in {time.perf_counter() - start:.1f} s; "
          f"{check_closed(rig.vertices, rig.faces).summary()}")
    results: dict = {"avatar": Path(args.avatar).name, "subject": args.subject, "rig_resolution": args.rig_resolution,
                     "rig_vertices": rig.num_vertices}
    if not args.protocol_only:
        results.update(speed(avatar, rig, args.exact_resolutions, args.exact_frames))
    if args.subject:
        print(f"animation protocol, subject {args.subject!r}, held-out motions {', '.join(HELD_OUT)} "
              "(pelvis-aligned):")
        results["protocol_resolution"] = args.protocol_resolution
        for mode in args.modes:
            results[f"protocol_{mode}"] = protocol(avatar, rig, args.subject, mode, args.protocol_resolution,
                                                   args.protocol_frames, dict(args.phenotype))
    if not args.no_results:
        write_result("animate_bench", args.tag or f"{Path(args.avatar).name}", results)


def speed(avatar: Avatar, rig, exact_resolutions: list[int], exact_frames: int) -> dict:
    """Fast mode's frames/s and exact mode's seconds per frame over walk_in_place, printed and returned."""
    start = time.perf_counter()
    field = avatar.guide_field(rig)
    print(f"exact mode's guide: {len(field.samples)} canonical samples, built in {time.perf_counter() - start:.1f} s "
          "(once per rig)")
    fps = fast_fps(avatar, rig, "walk_in_place")
    print(f"fast:  {fps:.1f} frames/s ({rig.num_vertices} vertices, normals included)")
    results: dict = {"fast_fps": round(fps, 2), "exact_s_per_frame": {}}
    for resolution in exact_resolutions:
        seconds, evaluations = exact_seconds(avatar, rig, "walk_in_place", resolution, exact_frames)
        print(f"exact: {seconds:.2f} s/frame at {resolution}³ ({evaluations} posed SDF points per frame)")
        results["exact_s_per_frame"][str(resolution)] = round(seconds, 3)
    return results


if __name__ == "__main__":
    main()
