"""Recording → avatar: preprocessing, pose initialisation, the PINA fit, the canonical mesh.

:func:`fit_recording` is what ``pina-studio fit`` and the GUI's **Fit** button run. It
reports every step through one callback of :class:`core.fit.FitProgress` (stages
``preprocess``, ``poses``, ``pretrain``, ``fit``, ``mesh``, ``done``), honours a cancel
flag between steps, and resumes an interrupted fit from the avatar folder's checkpoint.

Long captures: the fit trains on at most ``config.max_frames`` frames, evenly spread over
the capture (the preset decides: fast 40, standard 100, best 300); poses are fitted on
every ``pose_step``-th frame so that each training frame has its own fit while the pose
tracker still sees the motion densely enough to follow it.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from core.avatar import Avatar
from core.fit import PRESETS, CHECKPOINT, FitConfig, FitData, FitProgress, build_model, fit, select_frames
from core.frameset import frameset_for_recording
from core.pina import canonical_body

CANONICAL_MESH = "canonical.ply"

Report = Callable[[FitProgress], None]


def pose_step(frame_count: int, max_frames: int) -> int:
    """Fit poses on every k-th frame: about two pose fits per training frame, at most every frame."""
    return max(1, frame_count // (2 * max_frames))


def fit_recording(recording: str | Path, out_dir: str | Path, *, preset: str = "standard",
                  config: FitConfig | None = None, device: str = "cpu", resume: bool = True,
                  report: Report | None = None, should_stop: Callable[[], bool] | None = None,
                  mesh_resolution: int = 256, poses=None) -> Path | None:
    """Fit an avatar to a k4a recording; returns the avatar folder, or None when cancelled.

    ``config`` overrides the preset. ``poses`` (a :class:`core.pose_init.PoseTrack`) replaces
    the pose initialisation, e.g. ground-truth poses to measure the fit on its own. Raises CaptureError (bad recording, no person),
    FitError (divergence) with one sentence each.
    """
    from core.body import BodyModel
    from core.pose_init import fit_recording_poses

    config = config or PRESETS[preset]
    report = report or (lambda progress: None)
    stopped = should_stop or (lambda: False)
    out = Path(out_dir)
    started = time.perf_counter()

    def stage_report(stage: str) -> Callable[[int, int | None], None]:
        def callback(done: int, total: int | None) -> None:
            report(FitProgress(stage, done, total or done, {}, time.perf_counter() - started, float("nan")))
        return callback

    frameset = frameset_for_recording(recording, progress=stage_report("preprocess"), should_stop=stopped)
    if stopped():
        return None
    step = pose_step(len(frameset), config.max_frames)
    track = poses or fit_recording_poses(recording, device=device, frames=range(0, len(frameset), step),
                                         progress=stage_report("poses"), should_stop=stopped)
    if stopped():
        return None
    body_model = BodyModel.load(device)
    data = fit_data(frameset, track, config, body_model)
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


def fit_data(frameset, track, config: FitConfig, body_model) -> FitData:
    """Training frames: frames with a person and a pose fit of their own, evenly spread."""
    row_of_frame = {int(index): row for row, index in enumerate(frameset.frame_indices)}
    rows = np.array([row_of_frame[int(index)] for index in track.frame_indices])
    usable = track.valid & frameset.has_person()[rows]
    chosen = select_frames(usable, config.max_frames)
    device = body_model.device
    phenotype = torch.as_tensor(track.phenotype, dtype=torch.float32, device=device)
    return FitData(frameset=frameset, frames=rows[chosen],
                   poses=torch.as_tensor(track.poses[chosen], dtype=torch.float32, device=device),
                   trans=torch.as_tensor(track.trans[chosen], dtype=torch.float32, device=device),
                   body=canonical_body(body_model, phenotype))
