"""Pose initialisation on a synthetic capture: joint error against the ground truth and time per frame.

    .venv/bin/python bench/pose_bench.py [--frames 300] [--subject skirt] [--motion routine] [--device cpu] [--threads 1]

The capture: a clothed subject (:data:`capture.subjects.SUBJECTS`) playing the capture
routine (A-pose, a slow 360° turn while moving arms and legs), rendered with Kinect-like
sensor noise. Frames are rendered first (not timed); then the person clouds and the fit are
timed together. Joint error: distance between fitted and true joints (both ``core.body``
joints, depth-camera frame), over all joints and over the joints the camera sees (the
joint's pixel is on the person and the surface seen there lies less than 15 cm in front of
the joint). Targets (issue 3): < 30 mm mean, < 20 mm visible, < 0.2 s per frame on 2 cores.

Raised legs: a leg's knee and ankle errors in the frames where its true hip rotates more than
0.2 rad (the routine's knee raises) and in the others, and its hip's and knee's mean rotation
there, tracked and true. Under a skirt the tracker keeps the raised leg almost straight
(README, "Where the skirt still loses").
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from capture.subjects import SUBJECTS, BodySubject
from capture.synthetic import SyntheticSource
from core.body import BodyModel
from core.skeleton import JOINT_INDEX, JOINT_NAMES
from core.pose_init import FrameStatus, fit_pose_track

VISIBLE_DEPTH_MARGIN_M = 0.15
RAISED_HIP_RAD = 0.2  # a leg is raised where its true hip rotation exceeds this
LEGS = {side: tuple(JOINT_INDEX[f"{side}_{joint}"] for joint in ("hip", "knee", "ankle")) for side in ("left", "right")}


def render(subject_name: str, motion: str, frames: int):
    """Frames, calibration, true joints (N, 24, 3, camera frame), phenotype and true poses (N, 24, 3
    axis-angle; only the local rotations, joints 1-23, are used) of the benchmark capture."""
    subject = BodySubject(motion=motion, phenotype={"height": 0.65, "weight": 0.6, "gender": 0.3},
                          garments=SUBJECTS[subject_name], num_frames=frames)
    source = SyntheticSource(subject, render_color=False)
    rendered = [source.frame(index) for index in range(frames)]
    world_to_camera = source.ground_truth(0).world_to_camera
    joints = np.stack([subject.body_pose(index).transformed(world_to_camera).joints for index in range(frames)])
    return rendered, source.calibration, joints, subject.phenotype, subject.poses


def visible_joints(true_joints: np.ndarray, frames, calibration) -> np.ndarray:
    """(N, 24) bool: the joint's pixel has depth at most 15 cm in front of the joint."""
    uv, inside = calibration.depth.project(true_joints.reshape(-1, 3))
    uv = np.rint(np.where(inside[:, None], uv, 0)).astype(int).reshape(len(frames), -1, 2)
    inside = inside.reshape(len(frames), -1)
    visible = np.zeros(inside.shape, bool)
    for row, frame in enumerate(frames):
        u = np.clip(uv[row, :, 0], 0, frame.depth.shape[1] - 1)
        v = np.clip(uv[row, :, 1], 0, frame.depth.shape[0] - 1)
        seen = frame.depth[v, u].astype(float) / 1000.0
        visible[row] = inside[row] & (seen > 0) & (true_joints[row, :, 2] - seen < VISIBLE_DEPTH_MARGIN_M)
    return visible


def raised_leg_report(errors: np.ndarray, poses: np.ndarray, true_poses: np.ndarray) -> str:
    """Knee and ankle error (mm) of each leg in the frames where it is raised and elsewhere, and the
    mean hip and knee rotation (rad) tracked / true where it is raised."""
    lines = []
    for side, (hip, knee, ankle) in LEGS.items():
        raised = np.linalg.norm(true_poses[:, hip], axis=-1) > RAISED_HIP_RAD
        if not raised.any():
            continue

        def bend(joint: int, source: np.ndarray) -> float:
            return float(np.linalg.norm(source[raised, joint], axis=-1).mean())

        lines.append(f"{side} leg raised in {raised.sum():3d} frames: knee {errors[raised, knee].mean():5.1f} mm "
                     f"(else {errors[~raised, knee].mean():4.1f}), ankle {errors[raised, ankle].mean():5.1f} "
                     f"(else {errors[~raised, ankle].mean():4.1f}); hip rotation {bend(hip, poses):.2f} / "
                     f"{bend(hip, true_poses):.2f} rad, knee {bend(knee, poses):.2f} / {bend(knee, true_poses):.2f}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--subject", default="skirt", choices=sorted(SUBJECTS))
    parser.add_argument("--motion", default="routine")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--verbose", action="store_true", help="print every frame's mean joint error")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (1: comparable on a shared machine)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    start = time.perf_counter()
    frames, calibration, true_joints, true_phenotype, true_poses = render(args.subject, args.motion, args.frames)
    print(f"rendered {len(frames)} frames of '{args.subject}' / '{args.motion}' in {time.perf_counter() - start:.1f} s")
    body = BodyModel.load(args.device)
    start = time.perf_counter()
    track = fit_pose_track([(frame, calibration) for frame in frames], body=body, device=args.device)
    seconds = time.perf_counter() - start

    with torch.no_grad():
        fitted = body(torch.as_tensor(track.poses, device=body.device), torch.as_tensor(track.trans, device=body.device),
                      torch.as_tensor(track.phenotype, device=body.device)).joints.cpu().numpy()
    errors = 1000.0 * np.linalg.norm(fitted - true_joints, axis=-1)
    visible = visible_joints(true_joints, frames, calibration)
    flagged = {status.name: int((track.status == status).sum()) for status in FrameStatus if status != FrameStatus.FITTED}
    print(f"mean joint error      {errors.mean():6.1f} mm  (target < 30)")
    print(f"visible joint error   {errors[visible].mean():6.1f} mm  (target < 20; {visible.mean():.0%} of joints visible)")
    print(f"median / 95th pct     {np.median(errors):6.1f} / {np.percentile(errors, 95):.1f} mm")
    print(f"per-frame mean, worst {errors.mean(1).max():6.1f} mm at frame {int(errors.mean(1).argmax())}")
    if args.verbose:
        print("per-frame mean joint error (mm):", np.round(errors.mean(1)).astype(int).tolist())
        print("per-joint mean error (mm):", dict(zip(JOINT_NAMES, np.round(errors.mean(0)).astype(int).tolist())))
    print(raised_leg_report(errors, track.poses, true_poses))
    print(f"mean residual         {track.mean_residual_mm:6.1f} mm; flagged frames {flagged}")
    print(f"phenotype fitted      {np.round(track.phenotype, 2).tolist()}  true {np.round(true_phenotype, 2).tolist()}")
    print(f"time per frame        {seconds / len(frames):6.3f} s  (clouds + fit, target < 0.2; {seconds:.1f} s total)")


if __name__ == "__main__":
    main()
