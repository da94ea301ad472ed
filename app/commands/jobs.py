"""The end-to-end subcommands: ``demo`` (capture → avatar → .glb), ``batch`` (many recordings) and ``gui``."""

from __future__ import annotations

import argparse
from pathlib import Path

from app.commands.avatar import cmd_eval, cmd_export, cmd_fit
from app.commands.common import UsageError
from app.commands.recording import cmd_synth


def cmd_demo(args: argparse.Namespace) -> int:
    """The main job on the shipped synthetic default, end to end: a capture of a clothed
    subject doing the capture routine → an avatar (poses, PINA fit, canonical mesh) → its
    quality against the ground truth → a rigged .glb that walks.

    A rerun reuses the capture and resumes or reuses the fit, so an interrupted demo goes on.
    """
    from capture.synthetic import ground_truth_folder

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    recording, avatar = out / "capture.mkv", out / "avatar"
    common = {"quiet": args.quiet, "device": args.device}
    if recording.exists() and ground_truth_folder(recording).is_dir():
        print(f"reusing {recording}")
    else:
        cmd_synth(argparse.Namespace(subject=args.subject, motion="routine", seconds=args.seconds, fps=args.fps,
                                     seed=0, clean=False, out=recording, quiet=args.quiet, joint_map=None,
                                     printed=True, sensor="kinect"))
    code = cmd_fit(argparse.Namespace(file=recording, out=avatar, preset=args.preset, no_pose_opt=False,
                                      restart=False, no_texture=False, **common))
    if code != 0:  # interrupted: the rest needs the avatar
        return code
    cmd_eval(argparse.Namespace(avatar=avatar, gt=ground_truth_folder(recording), frames=4,
                                resolution=args.resolution // 2, device=args.device))
    cmd_export(argparse.Namespace(avatar=avatar, motion=["walk_in_place"], joint_map=None, baked=False,
                                  max_targets=None, resolution=args.resolution, out=out / "avatar.glb", **common))
    print(f"done: open {out / 'avatar.glb'} in Blender or a glTF viewer, or run `pina-studio gui {recording}`")
    return 0


def cmd_batch(args: argparse.Namespace) -> int:
    """Fit, mesh and export many recordings, one Ray task each (:mod:`app.batch`); exit 2 when a
    recording cannot be read (the others still run), else 1 when any failed in this run (a bad
    recording that failed before and has not changed is reported, and skipped)."""
    from app.batch import BatchEngineError, run_batch
    from app.batch_plan import (
        TABLE_CSV,
        TABLE_JSON,
        BatchInputError,
        BatchSettings,
        needs_work,
        plan_batch,
        reject_unreadable,
        summary,
    )
    from app.batch_progress import BatchView

    settings = BatchSettings(preset=args.preset, motions=_batch_motions(args.motion), resolution=args.resolution,
                             eval_frames=args.eval_frames, eval_resolution=args.eval_resolution,
                             cpus_per_fit=args.cpus_per_fit, gpus_per_fit=args.gpus_per_fit,
                             keypoints=not args.no_keypoints)
    try:
        jobs = plan_batch(args.recordings, args.out, settings)
        unchanged = {job.name for job in jobs if not needs_work(job)[0]}  # done, or bad input failed before
        unreadable = reject_unreadable(jobs)
        results = run_batch(jobs, jobs[0].folder.parent, address=args.address, local_cpus=args.local_cpus,
                            view=BatchView(jobs, quiet=args.quiet))
    except (BatchInputError, BatchEngineError) as error:
        raise UsageError(str(error).rstrip(".") + ".") from None
    out = jobs[0].folder.parent
    print(summary(results, unchanged))
    print(f"results table: {out / TABLE_CSV} and {out / TABLE_JSON}")
    if unreadable:
        return 2
    return 0 if all(result.status == "done" or result.name in unchanged for result in results) else 1


def _batch_motions(motions: list[str]) -> tuple[str, ...]:
    """The ``--motion`` values, each loaded once here so that a bad one stops the batch before it
    starts (MotionError); files as absolute paths, which every worker can open."""
    from core.motion.motion import load_motion

    for motion in motions:
        load_motion(motion)
    return tuple(str(Path(m).absolute()) if Path(m).suffix.lower() in (".bvh", ".npz", ".glb", ".gltf") else m
                 for m in motions)


def cmd_gui(args: argparse.Namespace) -> int:
    """Open the PINA Studio window, replaying FILE when given."""
    from app.main_window import run_gui

    return run_gui(args.file)
