"""The ``pina-studio`` command line: every job the GUI does, as a subcommand.

Each subcommand is a thin wrapper over one ``capture``/``core`` function, so the CLI,
the GUI and the tests run the same code; this module builds the parser and runs one, the
subcommands live in :mod:`app.commands` (recording, avatar, jobs). A problem with the user's input ends the
command with one sentence on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

from app import validation as check
from app.commands.avatar import cmd_animate, cmd_eval, cmd_export, cmd_fit, cmd_mesh, cmd_texture
from app.commands.common import StopOnSignals, UsageError
from app.commands.jobs import cmd_batch, cmd_demo, cmd_gui
from app.commands.recording import cmd_info, cmd_points, cmd_poses, cmd_record, cmd_synth
from app.user_errors import user_errors
from core.fit.config import CLI_PRESETS, PRESETS

EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130
__all__ = ["EXIT_INTERRUPTED", "EXIT_USER_ERROR", "StopOnSignals", "UsageError", "build_parser", "cmd_gui", "main"]


# ----------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    parser = check.Parser(prog="pina-studio", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    info = sub.add_parser("info", help="describe a recording (.mkv, .bag or RGB-D folder)")
    info.add_argument("file", type=check.recording, help=RECORDING_HELP)
    info.set_defaults(run=cmd_info)

    rec = sub.add_parser("record", help="record RGB-D frames to a k4a .mkv (a RealSense: to a .bag)")
    rec.add_argument("--source", choices=("synthetic", "kinect", "orbbec", "realsense"), default="synthetic")
    rec.add_argument("--seconds", type=check.seconds, default=5.0)
    rec.add_argument("--fps", type=int, choices=(5, 15, 30), default=30)
    rec.add_argument("--seed", type=check.integer(0, 2**32 - 1), default=0, help="noise seed of the synthetic source")
    rec.add_argument("--out", type=check.output_file(".mkv", ".bag"), required=True)
    rec.add_argument("--quiet", action="store_true", help="no progress bar")
    rec.set_defaults(run=cmd_record)

    pts = sub.add_parser("points", help="write one frame's segmented person as a .ply point cloud")
    pts.add_argument("file", type=check.recording, help=RECORDING_HELP)
    pts.add_argument("--frame", type=check.integer(0), default=0)
    pts.add_argument("--out", type=check.output_file(".ply"), required=True)
    pts.set_defaults(run=cmd_points)

    poses = sub.add_parser("poses", help="fit the body pose of every frame of a recording (saved beside it)")
    poses.add_argument("file", type=check.recording, help=RECORDING_HELP)
    poses.add_argument("--device", default="cpu", help="cpu or cuda")
    poses.add_argument("--refit", action="store_true", help="ignore poses saved by an earlier run")
    poses.add_argument("--no-keypoints", action="store_true",
                       help="track on depth alone, without the colour frames' 2-D keypoints")
    poses.add_argument("--quiet", action="store_true")
    poses.set_defaults(run=cmd_poses)

    synth = sub.add_parser("synth", help="write a synthetic capture of a clothed subject and its ground truth")
    synth.add_argument("--subject", default="skirt", help="body, skirt, top, trousers or outfit")
    synth.add_argument("--motion", default="routine",
                       help="routine (the capture routine), a shipped motion (turn, walk_in_place, arm_raises, "
                            "squat) or a file")
    synth.add_argument("--joint-map", type=check.input_file("joint map"), default=None, help=JOINT_MAP_HELP)
    synth.add_argument("--seconds", type=check.seconds, default=None, help="length (default: the whole motion)")
    synth.add_argument("--fps", type=int, choices=(5, 15, 30), default=30)
    synth.add_argument("--seed", type=check.integer(0, 2**32 - 1), default=0)
    synth.add_argument("--clean", action="store_true", help="no sensor noise")
    synth.add_argument("--printed", action="store_true",
                       help="printed clothes, a face and hair, and the colour camera's exposure/white-balance drift")
    synth.add_argument("--sensor", choices=("kinect", "femto_bolt", "d435"), default="kinect",
                       help="the camera imitated: its resolution, intrinsics and noise (d435 writes a .bag)")
    synth.add_argument("--out", type=check.output_file(".mkv", ".bag"), required=True)
    synth.add_argument("--quiet", action="store_true")
    synth.set_defaults(run=cmd_synth)

    fit_cmd = sub.add_parser("fit", help="fit a PINA avatar to a recording")
    fit_cmd.add_argument("file", type=check.recording, help=RECORDING_HELP)
    fit_cmd.add_argument("--preset", choices=CLI_PRESETS, default="standard")
    fit_cmd.add_argument("--out", type=check.output_folder, required=True, help="avatar folder")
    fit_cmd.add_argument("--device", default="cpu", help="cpu or cuda")
    fit_cmd.add_argument("--restart", action="store_true",
                         help="start over, ignoring a checkpoint in the avatar folder")
    fit_cmd.add_argument("--no-pose-opt", action="store_true", help="keep the initial poses (ablation)")
    fit_cmd.add_argument("--no-texture", action="store_true", help="skip the colour (texture) stage")
    fit_cmd.add_argument("--quiet", action="store_true")
    fit_cmd.set_defaults(run=cmd_fit)

    tex = sub.add_parser("texture", help="bake (again) an avatar's colour texture from its recording")
    tex.add_argument("avatar", type=check.input_path("avatar"))
    tex.add_argument("recording", type=check.recording, nargs="?",
                     help="default: the recording the avatar was fitted on")
    tex.add_argument("--size", type=int, choices=(512, 1024, 2048, 4096), default=2048, help="texture side (texels)")
    tex.add_argument("--frames", type=check.integer(1), default=100, help="training frames used at most")
    tex.add_argument("--device", default="cpu")
    tex.add_argument("--quiet", action="store_true")
    tex.set_defaults(run=cmd_texture)

    mesh = sub.add_parser("mesh", help="write an avatar's canonical (or posed) mesh")
    mesh.add_argument("avatar", type=check.input_path("avatar"))
    mesh.add_argument("--out", type=check.output_file(".ply", ".obj", ".glb"), required=True, help=".ply, .obj or .glb")
    mesh.add_argument("--frame", type=check.integer(0), default=None,
                      help="posed at this training frame instead (grey)")
    mesh.add_argument("--grey", action="store_true", help="the shape alone, meshed at --resolution, without colour")
    mesh.add_argument("--resolution", type=check.resolution, default=256)
    mesh.add_argument("--device", default="cpu")
    mesh.set_defaults(run=cmd_mesh)

    ev = sub.add_parser("eval", help="compare an avatar's posed meshes with a capture's ground truth")
    ev.add_argument("avatar", type=check.input_path("avatar"))
    ev.add_argument("--gt", type=check.input_path("ground truth"), required=True,
                    help="ground-truth folder (or its .mkv)")
    ev.add_argument("--frames", type=check.integer(1), default=10)
    ev.add_argument("--resolution", type=check.resolution, default=256)
    ev.add_argument("--device", default="cpu")
    ev.set_defaults(run=cmd_eval)

    export = sub.add_parser("export", help="write an avatar as a rigged glTF (.glb) with motion clips")
    export.add_argument("avatar", type=check.input_path("avatar"))
    export.add_argument("--motion", action="append", default=[], type=check.motion,
                        help="a shipped motion (turn, walk_in_place, arm_raises, squat), .npz, .bvh, .glb or "
                             ".gltf; repeatable")
    export.add_argument("--joint-map", type=check.input_file("joint map"), default=None, help=JOINT_MAP_HELP)
    export.add_argument("--baked", action="store_true",
                        help="bake the first motion's pose-dependent shape into morph targets")
    export.add_argument("--max-targets", type=check.integer(1), default=None,
                        help="most morph targets of a baked motion (frames kept; default 30)")
    export.add_argument("--resolution", type=check.resolution, default=256, help="grid of the canonical mesh")
    export.add_argument("--out", type=check.output_file(".glb", ".ply", ".obj"), required=True,
                        help=".glb (rigged), or .ply/.obj (canonical mesh)")
    export.add_argument("--grey", action="store_true", help="without the texture (a grey material)")
    export.add_argument("--device", default="cpu")
    export.add_argument("--quiet", action="store_true")
    export.set_defaults(run=cmd_export)

    anim = sub.add_parser("animate", help="write an avatar driven by a motion as a mesh sequence")
    anim.add_argument("avatar", type=check.input_path("avatar"))
    anim.add_argument("--motion", type=check.motion, required=True,
                      help="a shipped motion (walk_in_place, arm_raises, squat, turn), .npz, .bvh, .glb or .gltf")
    anim.add_argument("--joint-map", type=check.input_file("joint map"), default=None, help=JOINT_MAP_HELP)
    anim.add_argument("--mode", choices=("fast", "exact"), default="fast",
                      help="fast: skinned canonical mesh; exact: posed SDF per frame (pose-dependent shape)")
    anim.add_argument("--resolution", type=check.resolution, default=128,
                      help="grid cells per axis (canonical or posed)")
    anim.add_argument("--format", choices=("ply", "obj"), default="ply")
    anim.add_argument("--fps", type=check.frame_rate, default=None, help="resample the motion to this frame rate")
    anim.add_argument("--out", type=check.output_folder, required=True, help="folder for frame_0000.ply ...")
    anim.add_argument("--device", default="cpu")
    anim.add_argument("--quiet", action="store_true")
    anim.set_defaults(run=cmd_animate)

    demo = sub.add_parser("demo", help="the main job on the shipped synthetic default: capture → avatar → .glb")
    demo.add_argument("--out", type=check.output_folder, default=Path("demo"))
    demo.add_argument("--subject", default="trousers", help="body, skirt, top, trousers or outfit")
    demo.add_argument("--seconds", type=check.seconds, default=None,
                      help="length of the capture (default: the whole 12 s routine)")
    demo.add_argument("--fps", type=int, choices=(5, 15, 30), default=15)
    demo.add_argument("--preset", choices=tuple(PRESETS), default="fast")
    demo.add_argument("--resolution", type=check.integer(2 * check.MIN_RESOLUTION, check.MAX_RESOLUTION), default=256,
                      help="grid of the exported mesh (evaluation: half)")
    demo.add_argument("--device", default="cpu")
    demo.add_argument("--quiet", action="store_true")
    demo.set_defaults(run=cmd_demo)

    batch = sub.add_parser("batch", help="fit, mesh and export many recordings, one Ray task each (docs/batch.md)")
    batch.add_argument("recordings", nargs="+", type=check.input_path("recording or folder"), metavar="RECORDING",
                       help=".mkv, .bag or RGB-D folder recordings, or folders of them")
    batch.add_argument("--out", type=check.output_folder, required=True,
                       help="batch folder: OUT/<recording name>/ per recording, OUT/batch.csv and .json")
    batch.add_argument("--preset", choices=CLI_PRESETS, default="standard")
    batch.add_argument("--motion", action="append", default=[], type=check.motion,
                       help="a clip of the exported .glb (as for export); repeatable")
    batch.add_argument("--address", default=None,
                       help="auto (the Ray cluster this machine belongs to) or ray://HOST:10001; "
                            "default: a Ray on this machine, started and stopped by this command")
    batch.add_argument("--cpus-per-fit", type=check.integer(1), default=1, help="CPUs Ray reserves for each fit")
    batch.add_argument("--gpus-per-fit", type=check.non_negative_float(64), default=0.0,
                       help="GPUs Ray reserves for each fit (then fitted on cuda; 0.5: two fits share one)")
    batch.add_argument("--local-cpus", type=check.integer(1), default=None,
                       help="CPUs of this machine the local Ray may use (default: all)")
    batch.add_argument("--resolution", type=check.resolution, default=256, help="grid of the canonical mesh and .glb")
    batch.add_argument("--eval-frames", type=check.integer(1), default=10,
                       help="frames scored where a recording has a ground truth (F_gt/)")
    batch.add_argument("--eval-resolution", type=check.resolution, default=128)
    batch.add_argument("--no-keypoints", action="store_true",
                       help="track the poses on depth alone, without the colour frames' 2-D keypoints")
    batch.add_argument("--quiet", action="store_true", help="no progress lines, only the summary")
    batch.set_defaults(run=cmd_batch)

    gui = sub.add_parser("gui", help="open the PINA Studio window")
    gui.add_argument("file", type=check.recording, nargs="?", help="a recording to replay: " + RECORDING_HELP)
    gui.set_defaults(run=cmd_gui)
    return parser


RECORDING_HELP = ("a k4a .mkv (Azure Kinect, Femto), a RealSense .bag, or an RGB-D image folder "
                  "(TUM, Open3D, pina_rgbd.json; docs/sensors.md)")
JOINT_MAP_HELP = ('JSON {"source joint": "our joint", ...} placing a .bvh/.glb skeleton\'s joints where the '
                  "guessed mapping is wrong (our joints: pelvis, left_hip, ..., see docs/retargeting.md)")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: run one subcommand; user errors → one line on stderr, exit code 2;
    warnings (a pose far from every fitted one, BVH joints skipped) → one line each."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as stop:  # argparse has printed the help (0) or the argument's one-line error (2)
        return stop.code if isinstance(stop.code, int) else EXIT_USER_ERROR
    run: Callable[[argparse.Namespace], int] = args.run
    with warnings.catch_warnings():
        warnings.showwarning = _print_warning
        try:
            return run(args)
        except user_errors(UsageError) as error:
            print(f"pina-studio: error: {error}", file=sys.stderr)
            return EXIT_USER_ERROR
        except KeyboardInterrupt:
            print("pina-studio: interrupted; files written so far are kept.", file=sys.stderr)
            return EXIT_INTERRUPTED


def _print_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                   file: object = None, line: str | None = None) -> None:
    """A warning as one line on stderr, without Python's file, line and source echo (above a
    progress bar being drawn, not through it)."""
    from tqdm import tqdm

    tqdm.write(f"pina-studio: warning: {message}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
