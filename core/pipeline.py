"""Recording → avatar: preprocessing, pose initialisation, the PINA fit, the canonical mesh.

:func:`fit_recording` is what ``pina-studio fit`` and the GUI's **Fit** button run. It
reports every step through one callback of :class:`core.fit.FitProgress` (stages
``poses``, ``preprocess``, ``pretrain``, ``fit``, ``mesh``, ``done``, in this order), honours a cancel
flag between steps, and resumes an interrupted fit from the avatar folder's checkpoint.

Frame selection (long captures): poses are fitted on **every** frame first (forwards, then
backwards: :func:`core.pose_init.fit_pose_track`), because the
pose tracker follows the person from one frame to the next at the sensor's 30 fps (on the
capture routine, skirt: 21 mm mean joint error tracking every frame; every 2nd frame lost
the person for a second, up to 210 mm; every 9th or 27th frame lost them for good, 160 mm
mean). The fit then trains on at most ``config.max_frames`` of those frames (fast 40,
standard 100, best 300), evenly spread over the capture among the frames whose pose fit
succeeded, and only these are preprocessed into the FrameSet: a 3-minute capture at 30 fps
tracks 5,400 frames and preprocesses and trains on 100 of them.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np
import torch

from core.avatar import Avatar
from core.fit import PRESETS, CHECKPOINT, FitConfig, FitData, FitProgress, build_model, fit, select_frames
from core.frameset import FrameSet, frameset_for_recording
from core.pina import canonical_body

if TYPE_CHECKING:
    from core.body import BodyModel
    from core.pose_init import PoseTrack

CANONICAL_MESH = "canonical.ply"

Report = Callable[[FitProgress], None]


def fit_recording(recording: str | Path, out_dir: str | Path, *, preset: str = "standard",
                  config: FitConfig | None = None, device: str = "cpu", resume: bool = True,
                  report: Report | None = None, should_stop: Callable[[], bool] | None = None,
                  mesh_resolution: int = 256, poses: PoseTrack | None = None) -> Path | None:
    """Fit an avatar to a k4a recording; returns the avatar folder, or None when cancelled.

    ``config`` overrides the preset. ``poses`` (a :class:`core.pose_init.PoseTrack`) replaces
    the pose initialisation, e.g. ground-truth poses to measure the fit on its own. Raises CaptureError (bad recording, no person),
    FitError (divergence) with one sentence each.
    """
    from core.body import BodyModel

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
    if data is None:
        return None
    for progress in fit(data, config, body_model, out, device=device, resume=resume, should_stop=stopped):
        if progress.stage != "done":  # the pipeline's own "done" comes after the mesh
            report(progress)
    if stopped():
        return None
    model = build_model(data, config, body_model).to(device)
    model.load_state_dict(torch.load(out / CHECKPOINT, map_location=device, weights_only=False)["model"])
    Avatar.save(model, data, config, out, recording=str(recording), preset=preset)
    report(FitProgress("mesh", 0, 1, {}, time.perf_counter() - started, float("nan")))
    avatar = Avatar(model, body_model, config, data.frameset.frame_indices[data.frames], {})
    avatar.canonical_mesh(mesh_resolution).export(out / CANONICAL_MESH)
    report(FitProgress("done", 1, 1, {}, time.perf_counter() - started, 0.0))
    return out


def training_data(recording: str | Path, config: FitConfig, body_model: BodyModel, poses: PoseTrack | None,
                  stage_report: Callable[[str], Callable[[int, int | None], None]],
                  stopped: Callable[[], bool]) -> FitData | None:
    """Fit (or reuse) the poses of every frame, then preprocess the training frames; None when cancelled."""
    from core.pose_init import fit_recording_poses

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
    keep = np.flatnonzero(frameset.has_person())
    row_of_frame = {int(index): row for row, index in enumerate(track.frame_indices)}
    rows = np.array([row_of_frame[int(index)] for index in frameset.frame_indices[keep]], np.int64)
    device = body_model.device
    phenotype = torch.as_tensor(track.phenotype, dtype=torch.float32, device=device)
    return FitData(frameset=frameset, frames=keep,
                   poses=torch.as_tensor(track.poses[rows], dtype=torch.float32, device=device),
                   trans=torch.as_tensor(track.trans[rows], dtype=torch.float32, device=device),
                   body=canonical_body(body_model, phenotype),
                   clothing=torch.as_tensor(track.clothing_thickness_m, dtype=torch.float32, device=device))
