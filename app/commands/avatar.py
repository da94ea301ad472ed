"""The avatar subcommands: ``fit``, ``texture``, ``mesh``, ``eval``, ``export`` and ``animate``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from app.commands.common import FitBar, FractionBar, StopOnSignals, UsageError, load_avatar, texture_progress
from capture.frames import plural


def cmd_fit(args: argparse.Namespace) -> int:
    """Fit an avatar to a recording (poses are computed first if missing); Ctrl-C keeps a checkpoint."""
    from core.fit.config import PRESETS
    from core.pipeline import CANONICAL_MESH, fit_recording

    config = PRESETS[args.preset]
    if args.no_pose_opt:
        from dataclasses import replace

        config = replace(config, optimise_pose=False)
    bar = FitBar(args.quiet)
    try:
        with StopOnSignals() as stop:
            extra: dict[str, Any] = {"texture": None} if getattr(args, "no_texture", False) else {}
            out = fit_recording(args.file, args.out, preset=args.preset, config=config, device=args.device,
                                resume=not args.restart, report=bar, should_stop=stop, **extra)
    finally:
        bar.close()
    if out is None:
        print(f"pina-studio: interrupted; the fit so far is kept in {args.out}, and the same command "
              f"resumes it (add --restart to start over).", file=sys.stderr)
        return stop.exit_code
    from core.export.appearance import TEXTURE_FILE, has_appearance

    coloured = f", texture: {out / TEXTURE_FILE}" if has_appearance(out) else ""
    print(f"wrote the avatar to {out} (canonical mesh: {out / CANONICAL_MESH}{coloured})")
    return 0


def cmd_texture(args: argparse.Namespace) -> int:
    """Bake (again) the avatar's texture from its recording's colour frames."""
    from core.export.appearance import TEXTURE_FILE, AppearanceConfig, AppearanceError, texture_avatar

    avatar = load_avatar(args.avatar, args.device)
    recording = args.recording or avatar.meta.get("recording")
    if not recording or not Path(recording).exists():
        raise AppearanceError(f"The recording this avatar was fitted on ({recording or 'unknown'}) is not there; "
                              f"give it: `pina-studio texture {args.avatar} RECORDING.mkv`.")
    _check_length(avatar, args.avatar, recording)
    config = AppearanceConfig(texture_size=args.size, max_frames=args.frames)
    bar = FitBar(args.quiet)
    try:
        with StopOnSignals() as stop:
            report = texture_avatar(avatar, args.avatar, recording, config, should_stop=stop,
                                    progress=lambda done, total: bar(texture_progress(done, total)))
    finally:
        bar.close()
    if report is None:
        print("pina-studio: interrupted; the avatar's texture is unchanged.", file=sys.stderr)
        return stop.exit_code
    print(f"wrote {Path(args.avatar) / TEXTURE_FILE} ({args.size}²) from {report.frames} frames in "
          f"{report.seconds:.0f} s: {report.texels_seen} texels seen, {report.texels_filled} filled")
    return 0


def _check_length(avatar: Any, folder: Path, recording: str | Path) -> None:
    """AppearanceError when ``recording`` ends before the avatar's last training frame: it is not
    (or no longer all of) the recording the avatar was fitted on, so its frames cannot colour it."""
    from capture.source import open_recording
    from core.export.appearance import AppearanceError

    with open_recording(recording) as reader:
        count = reader.frame_count
    last = int(avatar.frame_indices.max())
    if count <= last:
        fitted = avatar.meta.get("recording") or "its recording"
        raise AppearanceError(f"{recording} has {plural(count, 'frame')}, but the avatar in {folder} was fitted on "
                              f"frames up to {last} of {fitted}: give the recording it was fitted on.")


def cmd_mesh(args: argparse.Namespace) -> int:
    """Write the avatar's canonical mesh, or its posed mesh at one training frame."""
    from core.export.appearance import has_appearance, load_appearance, write_textured_mesh
    from core.files import write_atomic

    avatar = load_avatar(args.avatar, args.device)
    suffix = args.out.suffix.lower()
    coloured = not args.grey and has_appearance(args.avatar, incomplete_is_error=True)
    if args.frame is None and suffix in (".ply", ".obj") and coloured:
        textured = load_appearance(args.avatar)
        paths = write_textured_mesh(textured, args.out)
        print(f"wrote {', '.join(str(p) for p in paths)}: {len(textured.vertices)} vertices, "
              f"{len(textured.faces)} faces, in colour (the mesh the texture was baked on)")
        return 0
    if args.frame is None:
        mesh = avatar.canonical_mesh(args.resolution)
    else:
        if not 0 <= args.frame < len(avatar.frame_indices):
            raise UsageError(f"{args.avatar} was fitted on {plural(len(avatar.frame_indices), 'frame')}; "
                               f"--frame must be between 0 and {len(avatar.frame_indices) - 1}.")
        mesh = avatar.posed_mesh(*avatar.frame_pose(args.frame), args.resolution)
        if suffix == ".ply" and coloured:
            mesh.visual.vertex_colors = _frame_colors(avatar, args.avatar, args.frame, mesh.vertices)
    write_atomic(args.out, lambda file: mesh.export(file, file_type=args.out.suffix.lower().lstrip(".")))
    print(f"wrote {args.out}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces")
    return 0


def _frame_colors(avatar: Any, folder: Path, frame: int, points: Any) -> Any:
    """(N, 3) uint8 texture colours of the posed mesh's ``points`` at training frame ``frame``."""
    from core.avatar.rig import pose_transforms
    from core.export.appearance import posed_colors, textured_rig

    pose, trans = avatar.frame_pose(frame)
    return posed_colors(textured_rig(avatar, folder), pose_transforms(avatar, pose[None], trans[None]), points)


def cmd_eval(args: argparse.Namespace) -> int:
    """IoU, Chamfer-L2, NC and volume ratio of the avatar's posed meshes against a capture's ground truth."""
    from capture.synthetic import load_ground_truth
    from core.mesh.evaluation import evaluate_avatar

    avatar = load_avatar(args.avatar, args.device)
    metrics = evaluate_avatar(avatar, load_ground_truth(args.gt), count=args.frames, resolution=args.resolution)
    for k, frame in enumerate(metrics.frames):
        print(f"  frame {k}: {frame.summary()}")
    print(f"mean over {len(metrics.frames)} frames: {metrics.mean.summary()}")
    return 0


def load_textured(folder: Path):
    from core.export.appearance import load_appearance

    return load_appearance(folder)


def cmd_export(args: argparse.Namespace) -> int:
    """Write the avatar as a rigged .glb with a clip per --motion, or its canonical mesh as .ply/.obj."""
    from core.export.gltf import DEFAULT_MAX_TARGETS, ExportError, export_glb, export_mesh
    from core.motion.motion import load_motion

    suffix = args.out.suffix.lower()  # .glb, .ply or .obj: checked by the parser, as is the folder
    if suffix != ".glb" and (args.motion or args.baked):
        raise ExportError(f"{args.out}: a {suffix} file holds only the canonical mesh; "
                          "write a .glb to include motions.")
    if args.baked and not args.motion:
        raise ExportError("--baked bakes the first --motion into morph targets; give one with --motion.")
    motions = [load_motion(motion, joint_map=args.joint_map) for motion in args.motion]
    from core.export.appearance import has_appearance, textured_rig, write_textured_mesh

    avatar = load_avatar(args.avatar, args.device)
    coloured = not getattr(args, "grey", False) and has_appearance(args.avatar, incomplete_is_error=True)
    if suffix != ".glb" and coloured:
        paths = write_textured_mesh(load_textured(args.avatar), args.out)
        print(f"wrote {', '.join(str(p) for p in paths)} (canonical Da-pose, in colour)")
        return 0
    if suffix != ".glb":
        mesh = avatar.canonical_mesh(args.resolution)
        export_mesh(mesh, args.out)
        print(f"wrote {args.out}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces (canonical Da-pose)")
        return 0
    with FractionBar(args.quiet) as bar:
        rig = textured_rig(avatar, args.avatar) if coloured else None
        max_targets = DEFAULT_MAX_TARGETS if args.max_targets is None else args.max_targets
        export_glb(avatar, args.out, motions, baked=motions[0] if args.baked else None, resolution=args.resolution,
                   rig=rig, progress=bar, max_targets=max_targets)
    clips = ", ".join(f"{motion.name} ({motion.num_frames} frames, {motion.duration:.2f} s)" for motion in motions)
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.1f} MB): 24-joint skin"
          + (", baseColorTexture" if coloured
             else " (grey: the avatar has no texture; `pina-studio texture` bakes one)")
          + (f", clips {clips}" if clips else ", no clips") + (f"; {motions[0].name} baked" if args.baked else ""))
    return 0


def cmd_animate(args: argparse.Namespace) -> int:
    """Write the avatar driven by a motion as a numbered mesh sequence, with a progress bar.

    Frames go to a hidden temporary folder beside ``--out``, renamed to ``--out`` once every
    frame is written: an interrupted run leaves nothing that looks complete.
    """
    import shutil

    from tqdm import tqdm

    from core.export.animate import animate, write_mesh_sequence
    from core.export.appearance import has_appearance, textured_rig
    from core.motion.motion import load_motion

    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        raise UsageError(f"{out} already exists and is not empty; choose another --out or remove it.")
    motion = load_motion(args.motion, joint_map=args.joint_map)
    if args.fps:
        motion = motion.resample(args.fps)
    avatar = load_avatar(args.avatar, args.device)
    coloured = has_appearance(args.avatar, incomplete_is_error=True)
    partial = out.with_name(f".{out.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    try:
        with tqdm(total=motion.num_frames, unit="frame", desc=f"animating ({args.mode})", disable=args.quiet) as bar:
            textured = textured_rig(avatar, args.avatar) if coloured else None
            rig = textured if args.mode == "fast" else None
            frames = animate(avatar, motion, args.mode, args.resolution, rig=rig, colour_rig=textured)
            paths = write_mesh_sequence(frames, partial, args.format, progress=lambda frame: bar.update(1))
        if out.exists():
            out.rmdir()  # empty, checked above
        partial.rename(out)
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    print(f"wrote {len(paths)} {args.format} frames of {motion.name or args.motion} ({args.mode}) to {out}")
    return 0
