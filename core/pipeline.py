"""Recording → avatar: preprocessing, pose initialisation, the PINA fit, the canonical mesh.

:func:`fit_recording` is what ``pina-studio fit`` and the GUI's **Fit** button run. It
reports every step through one callback of :class:`core.fit.loop.FitProgress` (stages
``poses``, ``preprocess``, [``draft``, ``refine``,] ``pretrain``, ``fit``, [``polish``,] ``mesh``,
[``texture``,] ``done``, in this order; the two in the first brackets where ``FitConfig.draft_iterations`` > 0, see
:func:`refined_data`, the polish where ``FitConfig.polish_iterations`` > 0, see :mod:`core.fit.loop`),
honours a cancel flag between steps, and resumes an interrupted fit from the avatar folder's
checkpoint.

Frame selection (long captures): poses are fitted on **every** frame first (forwards, then
backwards: :func:`core.tracking.pose_init.fit_pose_track`), because the pose tracker follows the person
from one frame to the next at the sensor's 30 fps (sparser frames lost the person:
``docs/experiments/defaults.md#frame-selection``). The fit then trains on at most
``config.max_frames`` of those frames (fast 40, standard 100, best 300), evenly spread over the
capture among the frames whose pose fit succeeded, and only these are preprocessed into the
FrameSet: a 3-minute capture at 30 fps tracks 5,400 frames and preprocesses and trains on 100 of them.
"""

from __future__ import annotations

import hashlib
import shutil
import time
import zipfile
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from core.avatar.avatar import Avatar
from core.export.appearance import AppearanceConfig, AppearanceError, BakeReport, texture_avatar
from core.files import CANONICAL_MESH, CHECKPOINT, DRAFT_FOLDER, REFINED_POSES, write_atomic
from core.fit.config import PRESETS, FitConfig
from core.fit.data import FitData, select_frames
from core.fit.frameset import FrameSet, frameset_for_recording
from core.fit.loop import FitProgress, build_model, fit
from core.model.pina import canonical_body

if TYPE_CHECKING:
    from core.body.body import BodyModel
    from core.tracking.pose_init import PoseTrack


Report = Callable[[FitProgress], None]
DEFAULT_TEXTURE = AppearanceConfig()
TINY_TEXTURE = AppearanceConfig(texture_size=256, bake_size=256, max_frames=8, padding_px=2)
"""The ``tiny`` preset's bake (checks the plumbing in seconds, as the preset does)."""


def fit_recording(recording: str | Path, out_dir: str | Path, *, preset: str = "standard",
                  config: FitConfig | None = None, device: str = "cpu", resume: bool = True,
                  report: Report | None = None, should_stop: Callable[[], bool] | None = None,
                  mesh_resolution: int = 256, poses: PoseTrack | None = None,
                  texture: AppearanceConfig | None = DEFAULT_TEXTURE) -> Path | None:
    """Fit an avatar to a k4a recording; returns the avatar folder, or None when cancelled.

    ``texture``: the appearance bake after the mesh (stage ``texture``, :mod:`core.export.appearance`;
    ``None`` skips it); a recording without colour gets a message and an avatar without colour.
    ``config`` overrides the preset. ``poses`` (a :class:`core.tracking.pose_init.PoseTrack`) replaces
    the pose initialisation, e.g. ground-truth poses to measure the fit on its own. Raises
    CaptureError (bad recording, no person), FitError (divergence) with one sentence each.
    """
    from core.body.body import BodyModel

    config = config or PRESETS[preset]
    report = report or (lambda progress: None)
    stopped = should_stop or (lambda: False)
    out = Path(out_dir)
    started = time.perf_counter()

    def stage_report(stage: str) -> Callable[[int, int | None], None]:
        def callback(done: int, total: int | None) -> None:
            report(FitProgress(stage, done, total or done, {}, time.perf_counter() - started, float("nan")))
        return callback

    body_model = BodyModel.load(device)
    data = training_data(recording, config, body_model, poses, stage_report, stopped)
    if data is not None and config.draft_iterations > 0:
        data = refined_data(recording, data, config, body_model, out, device=device, resume=resume,
                            report=report, stage_report=stage_report, should_stop=stopped)
    if data is None:
        return None
    for progress in fit(data, config, body_model, out, device=device, resume=resume, should_stop=stopped):
        if progress.stage != "done":  # the pipeline's own "done" comes after the mesh
            report(progress)
    if stopped():
        return None
    avatar = trained_avatar(data, config, body_model, out, device)
    Avatar.save(avatar.model, data, config, out, recording=str(recording), preset=preset)
    report(FitProgress("mesh", 0, 1, {}, time.perf_counter() - started, float("nan")))
    avatar.canonical_mesh(mesh_resolution).export(out / CANONICAL_MESH)
    if texture is DEFAULT_TEXTURE and config.max_frames <= PRESETS["tiny"].max_frames:
        texture = TINY_TEXTURE
    if texture is not None:
        if bake_stage(avatar, out, recording, texture, report, started, stopped) is None and stopped():
            return None
    report(FitProgress("done", 1, 1, {}, time.perf_counter() - started, 0.0))
    return out


def bake_stage(avatar: Avatar, out: Path, recording: str | Path, texture: AppearanceConfig, report: Report,
               started: float, stopped: Callable[[], bool]) -> BakeReport | None:
    """The ``texture`` stage: bake the avatar's colour into ``out``; a recording that cannot
    colour it (no colour track) is a message, not an error: the shape is kept."""
    def progress(done: int, total: int) -> None:
        report(FitProgress("texture", done, total, {}, time.perf_counter() - started, float("nan")))

    report(FitProgress("texture", 0, 1, {}, time.perf_counter() - started, float("nan")))
    try:
        return texture_avatar(avatar, out, recording, texture, progress=progress, should_stop=stopped)
    except AppearanceError as error:
        report(FitProgress("texture", 1, 1, {}, time.perf_counter() - started, float("nan"), str(error)))
        return None


def trained_avatar(data: FitData, config: FitConfig, body_model: BodyModel, folder: Path, device: str) -> Avatar:
    """The avatar in ``folder``'s checkpoint of a fit of ``data`` with ``config`` (on ``device``)."""
    model = build_model(data, config, body_model).to(device)
    model.load_state_dict(torch.load(folder / CHECKPOINT, map_location=device, weights_only=False)["model"])
    return Avatar(model, body_model, config, data.frameset.frame_indices[data.frames], {})


def training_data(recording: str | Path, config: FitConfig, body_model: BodyModel, poses: PoseTrack | None,
                  stage_report: Callable[[str], Callable[[int, int | None], None]],
                  stopped: Callable[[], bool]) -> FitData | None:
    """Fit (or reuse) the poses of every frame, then preprocess the training frames; None when cancelled."""
    from core.tracking.pose_init import fit_recording_poses

    track = poses or fit_recording_poses(recording, device=body_model.device, progress=stage_report("poses"),
                                         should_stop=stopped)
    if stopped():
        return None
    chosen = track.frame_indices[select_frames(track.valid, config.max_frames)]
    frameset = frameset_for_recording(recording, frames=chosen, progress=stage_report("preprocess"),
                                      should_stop=stopped)
    if stopped():
        return None
    return fit_data(frameset, track, body_model)


def fit_data(frameset: FrameSet, track: PoseTrack, body_model: BodyModel) -> FitData:
    """The frames of ``frameset`` that show a person, with their poses from ``track``."""
    from core.tracking.clothing import clothing_offsets_m

    keep = np.flatnonzero(frameset.has_person())
    row_of_frame = {int(index): row for row, index in enumerate(track.frame_indices)}
    rows = np.array([row_of_frame[int(index)] for index in frameset.frame_indices[keep]], np.int64)
    device = body_model.device
    phenotype = torch.as_tensor(track.phenotype, dtype=torch.float32, device=device)
    return FitData(frameset=frameset, frames=keep,
                   poses=torch.as_tensor(track.poses[rows], dtype=torch.float32, device=device),
                   trans=torch.as_tensor(track.trans[rows], dtype=torch.float32, device=device),
                   body=canonical_body(body_model, phenotype),
                   clothing=torch.as_tensor(clothing_offsets_m(body_model, phenotype, track.clothing_m),
                                            dtype=torch.float32, device=device))


def draft_config(config: FitConfig) -> FitConfig:
    """The draft fit of :func:`refined_data`: ``config``'s training frames, networks, loss weights
    and seed, ``config.draft_iterations`` stage-2 iterations, no polish (its poses are refined
    next), and at most the ``fast`` preset's pretraining and batch (a draft only has to show
    the clothed surface)."""
    fast = PRESETS["fast"]
    return replace(config, iterations=config.draft_iterations, draft_iterations=0, polish_iterations=0,
                   pretrain_iterations=min(config.pretrain_iterations, fast.pretrain_iterations),
                   frames_per_step=min(config.frames_per_step, fast.frames_per_step),
                   points_per_frame=min(config.points_per_frame, fast.points_per_frame))


def refined_data(recording: str | Path, data: FitData, config: FitConfig, body_model: BodyModel, out: Path, *,
                 device: str, resume: bool, report: Report,
                 stage_report: Callable[[str], Callable[[int, int | None], None]],
                 should_stop: Callable[[], bool]) -> FitData | None:
    """``data`` with its poses refined against a draft avatar (:mod:`core.tracking.refine`); None when cancelled.

    A draft fit (:func:`draft_config`, reported as stage ``draft``, its checkpoint in
    ``out/draft``), then each training frame's pose refitted on the draft's surface (stage
    ``refine``). The refined poses are saved in ``out`` with the data's and the draft's
    fingerprint, so a resumed fit skips both; the draft's folder goes once they are saved.
    """
    from core.tracking.pose_init import recording_observations
    from core.tracking.refine import refine_poses

    draft = draft_config(config)
    fingerprint = f"{data.fingerprint()}-{hashlib.sha256(repr(asdict(draft)).encode()).hexdigest()[:16]}"
    path = out / REFINED_POSES
    if resume and (saved := _saved_poses(path, fingerprint)) is not None:
        return _with_poses(data, *saved)
    folder = out / DRAFT_FOLDER
    total = draft.pretrain_iterations + draft.iterations
    for progress in fit(data, draft, body_model, folder, device=device, resume=resume, should_stop=should_stop):
        if progress.stage in ("pretrain", "fit"):
            done = progress.iteration + (draft.pretrain_iterations if progress.stage == "fit" else 0)
            report(FitProgress("draft", done, total, {}, progress.elapsed_s, progress.eta_s, progress.message,
                               model=progress.model))
    if should_stop():
        return None
    avatar = trained_avatar(data, draft, body_model, folder, device)
    observations = recording_observations(recording, avatar.frame_indices, device=device)
    refined = refine_poses(avatar, observations, progress=stage_report("refine"), should_stop=should_stop)
    if refined is None:
        return None
    write_atomic(path, lambda file: np.savez(file, fingerprint=fingerprint, poses=refined[0], trans=refined[1]))
    shutil.rmtree(folder, ignore_errors=True)
    return _with_poses(data, *refined)


def _saved_poses(path: Path, fingerprint: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(poses, trans) refined by an earlier run of the same draft, or None (none saved, another
    draft, or a damaged file, which the refinement then rewrites)."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as saved:
            if str(saved["fingerprint"]) == fingerprint:
                return saved["poses"], saved["trans"]
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None
    return None


def _with_poses(data: FitData, poses: np.ndarray, trans: np.ndarray) -> FitData:
    """``data`` with (F, 24, 3) poses and (F, 3) trans of its training frames replaced."""
    as_tensor = lambda values: torch.as_tensor(values, dtype=data.poses.dtype, device=data.poses.device)  # noqa: E731
    return replace(data, poses=as_tensor(poses), trans=as_tensor(trans))
