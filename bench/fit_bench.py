"""Benchmark the whole PINA pipeline on synthetic clothed captures; prints figures.

For each subject (skirt, thick top, trousers by default) a capture of the capture routine
(turning around while moving arms and legs, sensor noise on) is rendered once and cached;
then for each preset the pipeline runs end to end (preprocessing, pose initialisation,
fit, canonical mesh) and the paper's reconstruction protocol is applied: the posed mesh at
each of 10 evenly spaced training frames' optimised pose against that frame's ground-truth
mesh — IoU, Chamfer-L2 (cm), normal consistency — plus wall time (split into pose tracking,
which is cached beside the capture after its first run, the fit with its preprocessing, and
the canonical mesh), peak memory and the mean joint error of the training frames' poses
before and after the fit's pose optimisation. With ``--ablation`` the same preset runs again
with pose optimisation off, and a line after the two says on which metrics on beats off (on the
means over the seeds, with several); ``--true-poses`` starts from the ground-truth poses, to tell the
fit's errors from the pose initialisation's, and ``--pose-noise σ`` with it perturbs them by
temporally smooth noise, a tracker of known accuracy. Fast trousers, seed 0, ``--ablation``, σ
0 / 0.005 / 0.0075 / 0.01 rad: mean joint error 0 / 5.2 / 7.7 / 10.3 mm (after the fit's pose
optimisation – / 4.1 / 5.7 / 7.3), IoU with pose optimisation 0.926 / 0.915 / 0.905 / 0.884,
without 0.936 / 0.907 / 0.884 / 0.863; the tracker's 9.0 mm poses, which the fit barely
corrects (8.9), give 0.880. Another draw of the noise moves these by up to ±0.015.

``--true-parts root spine legs`` starts from the tracked poses with those parts' rotations (and,
with ``root``, the pelvis position) from the truth, to tell which part's tracking error costs
what (``docs/experiments/skirt-losses.md``).

The bench subjects have Anny's average build, which the pose tracker starts from; ``--phenotype
height=0.75 weight=0.65`` renders a capture of another build (cached under its own name) whose
body the tracker has to find (it reads the stature; a heavier body's girth goes into the clothing
thickness).

``--arm-style elbows_forward`` (or another style of :mod:`capture.arm_motions`) plays the routine
with arms that start and move away from the A-pose, as the arm bench of ``bench/pose_bench.py
--arms`` does (``docs/experiments/arm-tracking.md``); with ``--scan OBJ --subjects body`` the body is
the arm bench's scanned man of another body model (``scan_elbows``: ``--scan
../shared/data/bodies/scan_man_cc-by.obj --arm-style elbows_forward``). The joint errors' line
gives the elbows and wrists apart (with ``standard``, "before" is the draft's refined poses).

With ``--seeds 0 1 2`` each fit runs once per seed of the pose tracker's point subsample and
of the fit's sampling (poses cached per seed) and the mean and spread over the seeds are
printed: single runs differ by up to 0.02 IoU with the seed alone (fast, trousers:
0.869-0.886), so compare configurations on means.

Each run writes every fit's figures to ``bench/results/fit_bench-<tag>.json`` (:mod:`result_file`;
``--tag``, ``--no-results``); ``bench/results_table.py`` makes the README's table from such files.

Targets on the 2-core CPU (issue 4): standard IoU >= 0.90, Chamfer-L2 <= 1.0 cm,
NC >= 0.93 in under 15 minutes; fast under 3 minutes with IoU >= 0.85; pose optimisation
on beats off on every metric.

    .venv/bin/python bench/fit_bench.py --presets fast --subjects skirt --frames 300 [--seeds 0 1 2]
"""

from __future__ import annotations

import argparse
import resource
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from result_file import add_arguments, write_result
from scipy.ndimage import gaussian_filter1d

from capture.arm_motions import ARM_STYLES, arm_style_motion
from capture.synthetic import load_ground_truth, write_synthetic_capture
from core.avatar.avatar import Avatar
from core.body.body import PHENOTYPE_LABELS, BodyModel, cache_dir
from core.body.skeleton import JOINT_INDEX
from core.fit.config import PRESETS
from core.fit.loop import FitProgress
from core.mesh.evaluation import evaluate_avatar
from core.pipeline import fit_recording
from core.tracking.clothing import CLOTHING_PARAMS
from core.tracking.options import PoseFitOptions
from core.tracking.pose_init import PoseTrack, fit_recording_poses

SUBJECTS = {"skirt": "skirt", "top": "top", "trousers": "trousers", "body": "body"}  # body: unclothed (the arm bench)


def phenotype_item(item: str) -> tuple[str, float]:
    """One ``--phenotype`` item, ``"height=0.7"`` → ``("height", 0.7)``: an Anny phenotype value in
    0..1 (:data:`core.body.body.PHENOTYPE_LABELS`; the ones not given stay 0.5). An argparse ``type``."""
    name, _, value = item.partition("=")
    try:
        number = float(value)
    except ValueError:
        number = float("nan")
    if name not in PHENOTYPE_LABELS or not 0.0 <= number <= 1.0:
        raise argparse.ArgumentTypeError(f"NAME=VALUE with NAME one of {', '.join(PHENOTYPE_LABELS)} and VALUE "
                                         f"in 0..1, not {item!r}")
    return name, number


def phenotype_tag(phenotype: dict[str, float]) -> str:
    """The file-name tag of a non-default phenotype (``_height0.7_weight0.6``; ``""`` for the default)."""
    return "".join(f"_{name}{value:g}" for name, value in sorted(phenotype.items()))


def capture_tag(phenotype: dict[str, float], arm_style: str | None = None, scan: Path | None = None) -> str:
    """The file-name tag of a capture's body and arms (``_weight0.85_arms-elbows_forward``, ``_scan-NAME``)."""
    return (phenotype_tag(phenotype) + (f"_scan-{scan.stem}" if scan is not None else "")
            + (f"_arms-{arm_style}" if arm_style else ""))


def capture(subject: str, frames: int, folder: Path, phenotype: dict[str, float] | None = None,
            arm_style: str | None = None, scan: Path | None = None) -> Path:
    """The cached benchmark capture of ``subject`` (rendered on first use), with Anny's average
    body or ``phenotype`` (``{"height": 0.75}``, see :func:`phenotype_item`) or a scanned body of
    another model (``scan``: its ``.obj``, subject ``body``), playing the routine or, with
    ``arm_style``, the routine with those arms (:mod:`capture.arm_motions`)."""
    tag = capture_tag(phenotype or {}, arm_style, scan)
    path = folder / f"{subject}_{frames}{tag}.mkv"
    if not path.exists():
        started = time.perf_counter()
        motion = arm_style_motion(arm_style, num_frames=frames) if arm_style else "routine"
        write_synthetic_capture(path, subject=subject, motion=motion, num_frames=frames, fps=30, seed=0,
                                phenotype=phenotype or None, scan=scan)
        print(f"  rendered {path.name} in {time.perf_counter() - started:.0f} s")
    return path


def peak_rss_gib() -> float:
    """Peak resident memory of this process so far (GiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def ground_truth_poses(recording: Path) -> PoseTrack:
    """The capture's true body poses as a PoseTrack (the fit's upper bound, pose init aside)."""
    truth = load_ground_truth(recording)
    count = len(truth.pose)
    return PoseTrack(poses=truth.pose.astype(np.float32), trans=truth.trans.astype(np.float32),
                     phenotype=truth.phenotype.astype(np.float32), status=np.zeros(count, np.uint8),
                     residual_mm=np.zeros(count, np.float32), frame_indices=np.arange(count),
                     thickness=np.zeros((count, CLOTHING_PARAMS), np.float32))


TRUE_PARTS: dict[str, tuple[str, ...]] = {  # --true-parts: body parts whose pose comes from the truth
    "root": ("pelvis",),  # its orientation, and the pelvis position
    "spine": ("spine1", "spine2", "spine3"),
    "legs": tuple(f"{side}_{joint}" for side in ("left", "right") for joint in ("hip", "knee", "ankle", "foot")),
    "arms": tuple(f"{side}_{joint}" for side in ("left", "right")
                  for joint in ("collar", "shoulder", "elbow", "wrist", "hand")),
    "head": ("neck", "head"),
}


def with_true_parts(track: PoseTrack, recording: Path, parts: list[str]) -> PoseTrack:
    """``track`` with the rotations of the joints of ``parts`` (:data:`TRUE_PARTS`) replaced by the
    capture's true ones (local rotations, so a true leg hangs from the tracked pelvis unless
    ``root`` is among them; ``root`` brings the true pelvis position too). The clothing thickness
    stays the tracker's. Tells which part's tracking error costs the fit what."""
    truth = load_ground_truth(recording)
    poses, trans = track.poses.copy(), track.trans.copy()
    joints = [JOINT_INDEX[name] for part in parts for name in TRUE_PARTS[part]]
    poses[:, joints] = truth.pose[:, joints]
    if "root" in parts:
        trans = truth.trans.astype(np.float32)
    return replace(track, poses=poses, trans=trans)


POSE_NOISE_FRAMES = 5.0  # the noise's temporal correlation: a Gaussian of this σ in frames (the tracker's errors last)
POSE_NOISE_TRANS_M = 0.3  # pelvis translation noise, metres per radian of joint-angle noise


def perturbed(track: PoseTrack, sigma_rad: float, seed: int) -> PoseTrack:
    """``track`` with smooth Gaussian noise: σ ``sigma_rad`` on each local joint angle component
    (not the root's orientation), ``POSE_NOISE_TRANS_M · sigma_rad`` metres on the pelvis
    position, each correlated over ``POSE_NOISE_FRAMES`` frames so that neighbouring frames err
    alike, as a tracker's do."""
    rng = np.random.default_rng(seed)

    def smooth_unit(shape: tuple[int, ...]) -> np.ndarray:
        noise = gaussian_filter1d(rng.normal(size=shape), POSE_NOISE_FRAMES, axis=0)
        return noise / noise.std()

    poses = track.poses.copy()
    poses[:, 1:] += (sigma_rad * smooth_unit(poses[:, 1:].shape)).astype(np.float32)
    trans = track.trans + (POSE_NOISE_TRANS_M * sigma_rad * smooth_unit(track.trans.shape)).astype(np.float32)
    return replace(track, poses=poses, trans=trans)


ARM_JOINTS = {"elbows": [JOINT_INDEX[f"{side}_elbow"] for side in ("left", "right")],
              "wrists": [JOINT_INDEX[f"{side}_wrist"] for side in ("left", "right")]}


def joint_errors_mm(avatar: Avatar, body: BodyModel, recording: Path) -> tuple[np.ndarray, np.ndarray]:
    """(F, 24) joint errors (mm) of the training frames' initial and optimised poses against the truth."""
    truth = load_ground_truth(recording)
    frames = np.asarray(avatar.frame_indices)
    model = avatar.model

    def joints(pose: torch.Tensor, trans: torch.Tensor, phenotype: torch.Tensor) -> np.ndarray:
        return body(pose.float().cpu(), trans.float().cpu(), phenotype.float().cpu()).joints.numpy()

    true = truth.joints[frames]  # the scanned body's joints are its own skeleton's, not Anny's of its pose
    with torch.no_grad():
        start = joints(model.base_poses, model.base_trans, avatar.model_phenotype())
        optimised = joints(*model.poses(), avatar.model_phenotype())
    return 1000 * np.linalg.norm(start - true, axis=-1), 1000 * np.linalg.norm(optimised - true, axis=-1)


class StageClock:
    """Seconds spent in each of the pipeline's stages, from its progress reports."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._stage, self._since = "", time.perf_counter()

    def __call__(self, progress: FitProgress) -> None:
        if progress.stage != self._stage:
            self.lap()
            self._stage = progress.stage

    def lap(self) -> None:
        now = time.perf_counter()
        if self._stage:
            self.seconds[self._stage] = self.seconds.get(self._stage, 0.0) + now - self._since
        self._since = now

    def minutes(self) -> dict[str, float]:
        """Minutes of pose tracking, of the fit (the draft and its pose refinement included) and of the draft."""
        draft_s = sum(self.seconds.get(stage, 0.0) for stage in ("draft", "refine"))
        fit_s = draft_s + sum(self.seconds.get(stage, 0.0) for stage in ("preprocess", "pretrain", "fit", "polish"))
        return {"poses_min": round(self.seconds.get("poses", 0.0) / 60, 2), "fit_min": round(fit_s / 60, 2),
                "draft_min": round(draft_s / 60, 2), "mesh_s": round(self.seconds.get("mesh", 0.0), 1)}

    def summary(self) -> str:
        """Pose tracking, preprocessing + the draft with its pose refinement + the fit's stages, canonical meshing."""
        draft_s = sum(self.seconds.get(stage, 0.0) for stage in ("draft", "refine"))
        fit_s = draft_s + sum(self.seconds.get(stage, 0.0) for stage in ("preprocess", "pretrain", "fit", "polish"))
        draft = f" with the draft's {draft_s / 60:.1f}" if draft_s else ""
        return (f"poses {self.seconds.get('poses', 0.0) / 60:4.1f} min, fit {fit_s / 60:4.1f} min{draft}, "
                f"mesh {self.seconds.get('mesh', 0.0):3.0f} s")


def seeded(recording: Path, seed: int) -> Path:
    """The capture under a name of its own for ``seed`` (a symbolic link; seed 0: the capture
    itself), so that its poses and training frames are cached beside it apart from the others'."""
    if seed == 0:
        return recording
    link = recording.with_name(f"{recording.stem}.seed{seed}{recording.suffix}")
    if not link.exists():
        link.symlink_to(recording.name)
    return link


def run(recording: Path, preset: str, optimise_pose: bool, out: Path, resolution: int, true_poses: bool,
        device: str, overrides: dict[str, int], seed: int,
        pose_noise_rad: float = 0.0,
        true_parts: list[str] | None = None) -> tuple[str, tuple[float, float, float], dict[str, float]]:
    """One fit of ``recording``: its figures as a line, (IoU, Chamfer-L2 cm, NC) and every figure
    by name (for the result file). ``seed``
    seeds both the pose tracker's point subsample and the fit's sampling (and the noise of
    ``pose_noise_rad``, :func:`perturbed`, on the true poses); ``true_parts``: the tracked poses
    with those parts' from the truth (:func:`with_true_parts`)."""
    config = replace(PRESETS[preset], optimise_pose=optimise_pose, seed=seed, **overrides)
    started = time.perf_counter()
    fitted = seeded(recording, seed)
    clock = StageClock()
    if true_poses:
        poses = ground_truth_poses(recording)
        if pose_noise_rad:
            poses = perturbed(poses, pose_noise_rad, seed + 1)
    else:
        poses = fit_recording_poses(fitted, device=device, options=PoseFitOptions(seed=seed),
                                    progress=lambda done, total: clock(FitProgress("poses", done, total, {}, 0.0, 0.0)))
        if true_parts:
            poses = with_true_parts(poses, recording, true_parts)
    fit_recording(fitted, out, preset=preset, config=config, device=device, resume=False,
                  mesh_resolution=resolution, poses=poses, report=clock)
    clock.lap()
    wall = time.perf_counter() - started
    body = BodyModel.load()
    avatar = Avatar.load(out, body)
    metrics = evaluate_avatar(avatar, load_ground_truth(recording), count=10, resolution=resolution).mean
    start_errors, optimised_errors = joint_errors_mm(avatar, body, recording)
    start_mm, optimised_mm = start_errors.mean(), optimised_errors.mean()
    arms = "".join(f", {group} {start_errors[:, joints].mean():.1f} -> {optimised_errors[:, joints].mean():.1f}"
                   for group, joints in ARM_JOINTS.items())
    line = (f"{metrics.summary()}  wall {wall / 60:5.1f} min ({clock.summary()})  peak RSS {peak_rss_gib():.1f} GiB  "
            f"joint error {start_mm:.1f} -> {optimised_mm:.1f} mm{arms}")
    record = {"iou": round(metrics.iou, 4), "chamfer_l2_cm": round(metrics.chamfer_l2_cm, 3),
              "nc": round(metrics.normal_consistency, 4), "volume_ratio": round(metrics.volume_ratio, 4),
              "wall_min": round(wall / 60, 2), **clock.minutes(), "peak_rss_gib": round(peak_rss_gib(), 2),
              "joint_error_start_mm": round(float(start_mm), 2), "joint_error_fit_mm": round(float(optimised_mm), 2),
              **{f"{group}_error_fit_mm": round(float(optimised_errors[:, joints].mean()), 2)
                 for group, joints in ARM_JOINTS.items()}}
    return line, (metrics.iou, metrics.chamfer_l2_cm, metrics.normal_consistency), record


def spread(figures: list[tuple[float, float, float]]) -> str:
    """Mean and standard deviation over seeds of (IoU, Chamfer-L2 cm, NC)."""
    mean, deviation = np.mean(figures, axis=0), np.std(figures, axis=0, ddof=1)
    return (f"IoU {mean[0]:.3f} ± {deviation[0]:.3f}  Chamfer-L2 {mean[1]:5.2f} ± {deviation[1]:.2f} cm  "
            f"NC {mean[2]:.3f} ± {deviation[2]:.3f}  over {len(figures)} seeds")


def ablation_verdict(on: np.ndarray, off: np.ndarray, seeds: int) -> str:
    """One line comparing (IoU, Chamfer-L2 cm, NC) with pose optimisation on and off (means over
    ``seeds`` seeds): the differences, and the metrics on which on does not beat off (higher IoU
    and NC, lower Chamfer-L2 are better)."""
    better = (on[0] > off[0], on[1] < off[1], on[2] > off[2])
    losing = [name for name, wins in zip(("IoU", "Chamfer-L2", "NC"), better) if not wins]
    verdict = "on beats off on every metric" if not losing else f"on does not beat off on {', '.join(losing)}"
    over = f" (means over {seeds} seeds)" if seeds > 1 else ""
    return (f"pose opt on - off: IoU {on[0] - off[0]:+.3f}  Chamfer-L2 {on[1] - off[1]:+.2f} cm  "
            f"NC {on[2] - off[2]:+.3f}: {verdict}{over}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--subjects", nargs="+", default=list(SUBJECTS), choices=list(SUBJECTS))
    parser.add_argument("--presets", nargs="+", default=["fast", "standard"], choices=list(PRESETS))
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--ablation", action="store_true", help="also run each preset without pose optimisation")
    parser.add_argument("--resolution", type=int, default=256, help="meshing resolution for the metrics")
    parser.add_argument("--true-poses", action="store_true",
                        help="start from the ground-truth poses instead of the pose initialisation (diagnostic)")
    parser.add_argument("--pose-noise", type=float, default=0.0, metavar="RAD",
                        help="with --true-poses: perturb them by temporally smooth noise of this σ per joint angle "
                             "(0.0075: ~7.7 mm mean joint error; see the module doc)")
    parser.add_argument("--true-parts", nargs="+", default=[], choices=list(TRUE_PARTS),
                        help="start from the tracked poses with these parts' rotations from the truth (root: the "
                             "pelvis orientation and position too; diagnostic)")
    parser.add_argument("--work", type=Path, default=cache_dir() / "bench")
    parser.add_argument("--device", default="cpu", help="cpu or cuda: where poses and the fit run (metrics: CPU)")
    parser.add_argument("--iterations", type=int, help="override the presets' stage-2 iterations (tuning)")
    parser.add_argument("--pretrain-iterations", type=int, help="override the presets' stage-1 iterations (tuning)")
    parser.add_argument("--draft-iterations", type=int,
                        help="override the presets' draft (0: none; > 0: a draft fit of this many stage-2 iterations "
                             "whose surface refines the poses first)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0],
                        help="seeds of the pose tracker's point subsample and the fit's sampling; with several, "
                             "each fit is repeated per seed and the mean and spread printed (single runs differ "
                             "by up to 0.02 IoU with the seed alone)")
    parser.add_argument("--arm-style", choices=list(ARM_STYLES), default=None,
                        help="the routine with these arms (capture.arm_motions; the arm bench's styles)")
    parser.add_argument("--phenotype", nargs="+", default=[], type=phenotype_item, metavar="NAME=VALUE",
                        help="a subject of another build than Anny's average (e.g. height=0.75 weight=0.65): its "
                             "own capture and avatars; the pose tracker has to find its body")
    parser.add_argument("--scan", type=Path, default=None, metavar="OBJ",
                        help="a scanned body of another model instead of Anny (capture.scan_subject; subject body), "
                             "e.g. the arm bench's ../shared/data/bodies/scan_man_cc-by.obj")
    add_arguments(parser)
    args = parser.parse_args()
    phenotype = dict(args.phenotype)
    if args.pose_noise and not args.true_poses:
        parser.error("--pose-noise perturbs the true poses: give --true-poses too")
    if args.true_parts and args.true_poses:
        parser.error("--true-parts mixes the truth into the tracked poses: leave out --true-poses")
    overrides = {key: value for key, value in (("iterations", args.iterations),
                                               ("pretrain_iterations", args.pretrain_iterations),
                                               ("draft_iterations", args.draft_iterations)) if value is not None}
    # avatars of another build, of the true poses or noisy ones apart from the tracked ones'
    if args.scan is not None and (args.subjects != ["body"] or phenotype):
        parser.error("--scan renders the scanned body unclothed: give --subjects body and no --phenotype")
    if args.scan is not None and not args.scan.is_file():
        parser.error(f"--scan {args.scan}: no such file")
    tag = capture_tag(phenotype, args.arm_style, args.scan) + ("_true" if args.true_poses else "")
    if args.pose_noise:
        tag += f"_noise{args.pose_noise:g}"
    if args.true_parts:
        tag += "_true-" + "-".join(args.true_parts)
    args.work.mkdir(parents=True, exist_ok=True)
    runs: list[dict] = []
    print(f"fit bench: {args.frames}-frame captures of the routine, metrics on 10 frames at {args.resolution}^3")
    for subject in args.subjects:
        recording = capture(subject, args.frames, args.work, phenotype, args.arm_style, args.scan)
        for preset in args.presets:
            means = {}
            for optimise_pose in (True, False) if args.ablation else (True,):
                label = f"{subject:<9} {preset:<9} pose opt {'on ' if optimise_pose else 'off'}"
                figures = []
                for seed in args.seeds:
                    seed_tag = f"_seed{seed}" if seed else ""
                    out = args.work / f"avatar_{subject}_{preset}_{int(optimise_pose)}{tag}{seed_tag}"
                    line, metrics, record = run(recording, preset, optimise_pose, out, args.resolution,
                                                args.true_poses, args.device, overrides, seed, args.pose_noise,
                                                args.true_parts)
                    figures.append(metrics)
                    runs.append({"subject": subject, "preset": preset, "pose_opt": optimise_pose, "seed": seed,
                                 "frames": args.frames, "resolution": args.resolution, "variant": tag.lstrip("_"),
                                 **overrides, **record})
                    print(f"{label}{f'  seed {seed}' if len(args.seeds) > 1 else ''}  {line}", flush=True)
                if len(figures) > 1:
                    print(f"{label}  mean  {spread(figures)}", flush=True)
                means[optimise_pose] = np.mean(figures, axis=0)
            if args.ablation:
                print(f"{subject:<9} {preset:<9} {ablation_verdict(means[True], means[False], len(args.seeds))}",
                      flush=True)
    if runs and not args.no_results:
        seeds = "" if args.seeds == [0] else "-seeds" + "-".join(str(seed) for seed in args.seeds)
        default_tag = "-".join([*args.presets, *args.subjects]) + tag + ("-ablation" if args.ablation else "") + seeds
        write_result("fit_bench", args.tag or default_tag, runs)


if __name__ == "__main__":
    main()
