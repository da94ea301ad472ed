"""The recording subcommands: ``info``, ``record``, ``points``, ``poses`` and ``synth``."""

from __future__ import annotations

import argparse
from pathlib import Path

from app.commands.common import UsageError, count_progress
from capture.frames import CaptureError, plural


def cmd_info(args: argparse.Namespace) -> int:
    """Print what a recording holds: format, tracks, modes, frame count, duration, intrinsics."""
    from capture.source import open_recording

    with open_recording(args.file) as reader:
        print(describe_recording(reader))
    return 0


def describe_recording(reader) -> str:
    """A human-readable summary of an open recording (:func:`capture.source.open_recording`)."""
    calibration = reader.calibration
    lines = [f"{reader.path}", f"  format       {getattr(reader, 'kind', 'k4a .mkv')}, {calibration.sensor}"]
    for track in getattr(reader, "tracks", []):
        fourcc = f" {track.fourcc}" if track.fourcc else ""
        mode = f"  mode {track.mode}" if track.mode else ""
        lines.append(f"  track {track.name:<6} {track.codec}{fourcc}  {track.width}x{track.height}{mode}")
    lines.append(f"  depth mode   {reader.depth_mode}")
    lines.append(f"  colour mode  {reader.color_mode or 'none'}")
    scale = getattr(reader, "depth_scale_m", 0.001)
    lines.append(f"  depth unit   {scale * 1000:.4g} mm")
    lines.append(f"  frames       {reader.frame_count} at {reader.fps} fps, {reader.duration_s:.2f} s")
    if getattr(reader, "truncation", None) is not None:
        lines.append(f"  cut short    it {reader.truncation.describe()}; only the whole frames above play")
    serial = getattr(reader, "tags", {}).get("K4A_DEVICE_SERIAL_NUMBER")
    if serial:
        lines.append(f"  device       serial {serial}")
    for name, cam in (("depth", calibration.depth), ("colour", calibration.color)):
        lines.append(f"  {name:<6} intrinsics {cam.width}x{cam.height}  fx {cam.fx:.2f}  fy {cam.fy:.2f}  "
                     f"cx {cam.cx:.2f}  cy {cam.cy:.2f}  {cam.model}")
    return "\n".join(lines)


def open_live_source(name: str, *, seconds: float, fps: int, seed: int):
    """The frame source behind ``record --source``: the synthetic renderer, a Kinect (or a Femto
    through Orbbec's K4A wrapper), a Femto through pyorbbecsdk, or a RealSense."""
    if name == "synthetic":
        from capture.synthetic import SyntheticSource

        return SyntheticSource(num_frames=max(1, round(seconds * fps)), fps=fps, seed=seed)
    if name == "orbbec":
        from capture.orbbec import OrbbecSource

        return OrbbecSource(fps=fps)
    if name == "realsense":
        from capture.realsense import RealSenseSource

        return RealSenseSource(fps=fps)
    from capture.kinect import KinectSource, kinect_status

    available, reason = kinect_status()
    if not available:
        raise CaptureError(reason)
    return KinectSource(fps=fps)


def cmd_record(args: argparse.Namespace) -> int:
    """Record from a source into a k4a ``.mkv``, with a progress bar; Ctrl-C keeps the file."""
    from tqdm import tqdm

    from capture.recording import record

    source = open_live_source(args.source, seconds=args.seconds, fps=args.fps, seed=args.seed)
    total = round(args.seconds * args.fps)
    with source, tqdm(total=total, unit="frame", desc="recording", disable=args.quiet) as bar:
        summary = record(source, args.out, seconds=args.seconds, on_frame=lambda frame, n: bar.update(1))
    print(f"wrote {summary.path}: {summary.frames} frames, {summary.duration_s:.2f} s, "
          f"{summary.dropped} dropped")
    return 0


def cmd_points(args: argparse.Namespace) -> int:
    """Write the segmented person of one frame as a coloured point cloud with normals."""
    from capture.source import open_recording
    from core.files import replace_atomic
    from core.tracking.pointcloud import person_cloud, save_ply

    reader = open_recording(args.file)
    with reader:
        count = reader.frame_count
        if not 0 <= args.frame < count:
            raise UsageError(f"{reader.path} has {plural(count, 'frame')}; --frame must be between 0 and {count - 1}.")
        cloud = person_cloud(reader.frame(args.frame), reader.calibration)
    if len(cloud) == 0:
        raise CaptureError(f"No person was found in frame {args.frame} of {args.file}; "
                           "stand 0.5-4 m in front of the camera.")
    replace_atomic(args.out, lambda temporary: save_ply(cloud, temporary))
    print(f"wrote {args.out}: {len(cloud)} points with normals and colour")
    return 0


def cmd_poses(args: argparse.Namespace) -> int:
    """Fit (or reuse) the per-frame body poses of a recording, with a progress bar."""
    from tqdm import tqdm

    from core.tracking.pose_init import fit_recording_poses

    with tqdm(unit="frame", desc="fitting poses (2 passes)", disable=args.quiet) as bar:
        track = fit_recording_poses(args.file, device=args.device, progress=count_progress(bar), reuse=not args.refit,
                                    detect_keypoints=not args.no_keypoints)
    fitted = int(track.valid.sum())
    print(f"{fitted} of {len(track.valid)} frames fitted, mean residual {track.mean_residual_mm:.1f} mm")
    return 0


def cmd_synth(args: argparse.Namespace) -> int:
    """Write a synthetic capture of a (clothed) subject and its ground truth."""
    from tqdm import tqdm

    from capture.synthetic import write_synthetic_capture

    motion = args.motion
    if args.joint_map is not None:
        from core.motion.motion import RETARGETED_SUFFIXES, load_motion

        if Path(args.motion).suffix.lower() not in RETARGETED_SUFFIXES:
            raise UsageError(f"--joint-map places the joints of a {', '.join(RETARGETED_SUFFIXES)} motion, "
                             f"not of {args.motion}.")
        motion = load_motion(args.motion, joint_map=args.joint_map)
    frames = max(1, round(args.seconds * args.fps)) if args.seconds else None
    with tqdm(unit="frame", desc="rendering", disable=args.quiet) as bar:
        summary = write_synthetic_capture(args.out, subject=args.subject, motion=motion, num_frames=frames,
                                          fps=args.fps, seed=args.seed, noise=not args.clean,
                                          progress=count_progress(bar),
                                          textured=getattr(args, "printed", False),
                                          sensor=getattr(args, "sensor", "kinect"))
    print(f"wrote {summary.path} ({summary.frames} frames, {summary.duration_s:.2f} s) "
          f"and its ground truth in {summary.ground_truth}")
    return 0
