"""One recording of a batch, start to end: what each Ray task of ``pina-studio batch`` runs.

:func:`process_recording` runs the stages of :data:`app.batch_plan.STAGES` for one
:class:`app.batch_plan.BatchJob`, calling the functions the single-recording commands call
(``poses``: :func:`core.tracking.pose_init.fit_recording_poses`, ``fit``: :func:`core.pipeline.fit_recording`,
which also meshes, ``mesh``: :meth:`core.avatar.avatar.Avatar.canonical_mesh`, ``export``:
:func:`core.export.gltf.export_glb`, ``quality``: :func:`core.mesh.evaluation.evaluate_avatar` where the
recording has a synthetic ground truth ``F_gt/``), in the same process rather than as CLI
subprocesses, so progress arrives as callbacks and errors as exceptions. It needs no Ray, so the
benchmark runs the same function one recording after another to measure the engine's overhead.

Each stage is skipped when ``DIR/<stem>/result.json`` records it finished with the same inputs
(:func:`app.batch_plan.stage_keys`) and its files are there; an interrupted fit resumes from its
checkpoint (``DIR/<stem>/avatar/checkpoint.pt``), so a task that Ray retries after its worker
died continues the fit rather than restarting it. The recording is linked into ``DIR/<stem>/``
so that its pose and frame caches are written there, not beside a recording that may sit on a
read-only share.

Bad input (a corrupt recording, no person in view) ends the task with its one sentence as the
result; it is not raised, so Ray does not retry what would fail again.
"""

from __future__ import annotations

import json
import math
import os
import resource
import signal
import time
import traceback
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from app.batch_plan import (
    ATTEMPTS_FILE,
    LOG_FILE,
    STATUS_FILE,
    BatchJob,
    RecordingResult,
    load_result,
    output_paths,
    recording_stamp,
    save_result,
    stage_done,
    stage_keys,
)
from core.files import write_atomic

STATUS_EVERY_S = 0.5  # at most two status-file writes a second per task (a shared filesystem is slow)


@dataclass
class _Task:
    """The state of one task while its stages run (what the stage functions share)."""

    job: BatchJob
    result: RecordingResult
    keys: dict[str, str]
    recording: Path  # the linked recording in DIR/<stem>/ (or the original)
    status: _Status
    log: Callable[[str], None]
    avatar: Any = None  # core.avatar.avatar.Avatar, loaded once for mesh, export and quality
    seconds: dict[str, float] = field(default_factory=dict)

    def loaded_avatar(self):
        if self.avatar is None:
            from core.avatar.avatar import Avatar
            from core.body.body import BodyModel

            device = self.job.settings.device
            self.avatar = Avatar.load(output_paths(self.job)["avatar"], BodyModel.load(device), device)
        return self.avatar


def process_recording(job: BatchJob, run_id: str, *, kill_at: str | None = None) -> dict[str, Any]:
    """Run every stage of ``job`` not yet done; returns its :class:`RecordingResult` as JSON.

    ``run_id`` names the batch run, so that ``attempts`` counts the tasks started for it (a
    retried task is attempt 2). ``kill_at`` (``"STAGE:ITERATION"``, a test hook) makes the
    first attempt kill its own process with SIGKILL when that stage reports that iteration, as a
    worker that dies (out of memory, a lost machine) would.
    """
    job.folder.mkdir(parents=True, exist_ok=True)
    attempt = _count_attempt(job, run_id)
    log = _logger(job.folder / LOG_FILE)
    log(f"attempt {attempt} of batch run {run_id} on pid {os.getpid()}")
    previous = load_result(job)
    result = RecordingResult(recording=str(job.recording), name=job.name, status="running",
                             preset=job.settings.preset, attempts=attempt, run_id=run_id,
                             stages=dict(previous.stages) if previous else {},
                             quality=dict(previous.quality) if previous else {})
    status = _Status(job.folder / STATUS_FILE, run_id, attempt, kill_at, log)
    try:
        result.recording_stamp = recording_stamp(job.recording)
        task = _Task(job, result, stage_keys(job, result.recording_stamp), linked_recording(job), status, log)
        with warnings.catch_warnings():
            warnings.showwarning = lambda message, *rest, **kw: log(f"warning: {message}")
            _run_stages(task)
        result.status, result.outputs = "done", {name: str(path) for name, path in output_paths(job).items()}
    except Exception as error:  # noqa: BLE001 - every failure becomes this recording's result, the batch goes on
        _failed(result, error, job, log)
    result.peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    save_result(job, result)
    status.finish(result.status)
    log(f"{result.status}" + (f": {result.reason}" if result.reason else ""))
    return result.to_json()


def _run_stages(task: _Task) -> None:
    """Each stage in order, skipping those done; the result is saved after each one."""
    for stage, run in _STAGES:
        if stage_done(task.job, task.result, stage, task.keys):
            continue
        task.log(f"stage {stage}")
        task.status.update(stage, 0, 0)
        started = time.perf_counter()
        finished = run(task) or {stage: time.perf_counter() - started}
        for name, seconds in finished.items():
            task.result.stages[name] = {"seconds": seconds, "key": task.keys[name]}
            task.result.ran.append(name)
        save_result(task.job, task.result)


def _failed(result: RecordingResult, error: Exception, job: BatchJob, log: Callable[[str], None]) -> None:
    """Record ``error``: a user error's sentence as it is (bad input), anything else as an internal error."""
    from app.user_errors import user_errors

    result.status = "failed"
    if isinstance(error, (*user_errors(), FileNotFoundError)):
        link = str(job.folder / job.recording.name)  # the sentence names the recording, not its link
        result.kind, result.reason = "input", str(error).replace(link, str(job.recording))
    else:
        log(traceback.format_exc())
        result.kind = "internal"
        result.reason = (f"internal error ({type(error).__name__}: {error}); the traceback is in "
                         f"{job.folder / LOG_FILE}")


# ---------------------------------------------------------------------- the stages
def _poses(task: _Task) -> None:
    """Fit (or reuse) every frame's pose, as ``pina-studio poses`` does."""
    from core.tracking.pose_init import fit_recording_poses

    settings = task.job.settings
    fit_recording_poses(task.recording, device=settings.device, progress=task.status.stage("poses"),
                        detect_keypoints=settings.keypoints)


def _fit(task: _Task) -> dict[str, float]:
    """Fit the avatar (resuming its checkpoint) and mesh it, as ``pina-studio fit`` does; the
    seconds of the fit and of its canonical mesh, told apart by the fit's ``mesh`` report."""
    from core.fit.config import PRESETS
    from core.pipeline import fit_recording

    settings = task.job.settings
    config = replace(PRESETS[settings.preset], threads=max(1, int(settings.cpus_per_fit)))
    started = time.perf_counter()
    marks: dict[str, float] = {}

    def report(progress) -> None:
        if progress.message:
            task.log(progress.message)
        if progress.stage == "mesh":
            marks.setdefault("mesh", time.perf_counter())
        task.status.update(progress.stage, progress.iteration, progress.total, progress.eta_s)

    fit_recording(task.recording, output_paths(task.job)["avatar"], preset=settings.preset, config=config,
                  device=settings.device, report=report, mesh_resolution=settings.resolution)
    meshed = marks.get("mesh", time.perf_counter())
    return {"fit": meshed - started, "mesh": time.perf_counter() - meshed}


def _mesh(task: _Task) -> None:
    """The canonical mesh at the batch's resolution, as ``pina-studio mesh`` writes it (the fit
    already meshed: this runs when only the resolution changed)."""
    path = output_paths(task.job)["mesh"]
    mesh = task.loaded_avatar().canonical_mesh(task.job.settings.resolution)
    write_atomic(path, lambda file: mesh.export(file, file_type="ply"))


# Texture (the appearance issue): once core has the function that the CLI's texture command calls,
# add a ("texture", _texture) stage here, after the mesh and before the export, and name it in
# app.batch_plan.STAGES (its key, its output files); the glTF export then picks up the texture.


def _export(task: _Task) -> None:
    """The rigged glTF with a clip per motion, as ``pina-studio export`` writes it."""
    from core.export.gltf import export_glb
    from core.motion.motion import load_motion

    settings = task.job.settings
    motions = [load_motion(motion) for motion in settings.motions]
    update = task.status.update
    export_glb(task.loaded_avatar(), output_paths(task.job)["glb"], motions, resolution=settings.resolution,
               progress=lambda fraction, text: update("export", round(100 * fraction), 100))


def _quality(task: _Task) -> dict[str, float | None]:
    """IoU, Chamfer-L2, NC and volume ratio against the recording's ground truth ``F_gt/``, as
    ``pina-studio eval`` measures them; nothing (and no time) where the recording has none."""
    from capture.synthetic import ground_truth_folder, load_ground_truth

    folder = ground_truth_folder(task.job.recording)
    if not folder.is_dir():
        task.result.quality = {}
        return {"quality": None}
    from core.mesh.evaluation import evaluate_avatar

    started = time.perf_counter()
    settings = task.job.settings
    metrics = evaluate_avatar(task.loaded_avatar(), load_ground_truth(folder), count=settings.eval_frames,
                              resolution=settings.eval_resolution, progress=task.status.stage("quality"))
    mean = metrics.mean
    task.result.quality = {"iou": mean.iou, "chamfer_l2_cm": mean.chamfer_l2_cm,
                           "normal_consistency": mean.normal_consistency, "volume_ratio": mean.volume_ratio}
    return {"quality": time.perf_counter() - started}


_STAGES: tuple[tuple[str, Callable[[_Task], dict | None]], ...] = (
    ("poses", _poses), ("fit", _fit), ("mesh", _mesh), ("export", _export), ("quality", _quality))


# ---------------------------------------------------------------------- files of a task
def linked_recording(job: BatchJob) -> Path:
    """``DIR/<name>/<name>.mkv`` (``.bag``, an RGB-D folder's name), a symbolic link to the recording, so
    that the caches that :mod:`core.tracking.pose_init` and :mod:`core.fit.frameset` keep beside a
    recording land in the job's folder; the recording itself where no link can be made (a file of
    that name is in the way, a filesystem without links)."""
    link = job.folder / job.recording.name
    try:
        if link.exists() and link.resolve() == job.recording.resolve():
            return link
        if link.is_symlink():
            link.unlink()
        if link.exists():
            return job.recording
        link.symlink_to(job.recording)
        return link
    except OSError:
        return job.recording


def _count_attempt(job: BatchJob, run_id: str) -> int:
    """1 for the first task of batch run ``run_id`` on this recording, 2 for Ray's first retry, ..."""
    path = job.folder / ATTEMPTS_FILE
    try:
        saved = json.loads(path.read_text())
        count = int(saved["count"]) if saved.get("run_id") == run_id else 0
    except (OSError, ValueError, KeyError, TypeError):
        count = 0
    text = json.dumps({"run_id": run_id, "count": count + 1})
    write_atomic(path, lambda file: file.write(text.encode()))
    return count + 1


def attempts_of(job: BatchJob, run_id: str) -> int:
    """How many tasks batch run ``run_id`` started for ``job`` (0: none started yet)."""
    try:
        saved = json.loads((job.folder / ATTEMPTS_FILE).read_text())
        return int(saved["count"]) if saved.get("run_id") == run_id else 0
    except (OSError, ValueError, KeyError, TypeError):
        return 0


def _logger(path: Path) -> Callable[[str], None]:
    """A function appending a time-stamped line to ``path`` (the recording's ``batch.log``)."""
    def log(text: str) -> None:
        with path.open("a", encoding="utf-8") as file:
            file.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')} {text.rstrip()}\n")
    return log


class _Status:
    """The task's progress in ``DIR/<stem>/status.json`` for the driver's display: stage, iteration,
    total, ETA (seconds, of the stage; the fit's own estimate where it gives one), attempt."""

    def __init__(self, path: Path, run_id: str, attempt: int, kill_at: str | None, log: Callable[[str], None]):
        self.path, self.run_id, self.attempt, self.log = path, run_id, attempt, log
        self.kill_at = _parse_kill_at(kill_at) if attempt == 1 else None
        self.stage_name, self.stage_started, self.written = "", time.perf_counter(), 0.0

    def stage(self, name: str) -> Callable[[int, int | None], None]:
        """A ``progress(done, total)`` callback reporting as stage ``name``."""
        def progress(done: int, total: int | None = None) -> None:
            self.update(name, done, total or done)
        return progress

    def update(self, stage: str, iteration: int, total: int, eta_s: float = float("nan")) -> None:
        now = time.perf_counter()
        if stage != self.stage_name:
            self.stage_name, self.stage_started = stage, now
        self._maybe_die(stage, iteration)
        if math.isnan(eta_s) and iteration > 0:  # no estimate of the fit's own: from this stage's pace
            eta_s = (now - self.stage_started) / iteration * max(0, total - iteration)
        if now - self.written >= STATUS_EVERY_S or iteration == 0:
            self._write({"stage": stage, "iteration": iteration, "total": total,
                         "eta_s": None if math.isnan(eta_s) else eta_s})
            self.written = now

    def finish(self, status: str) -> None:
        self._write({"stage": status, "iteration": 0, "total": 0, "eta_s": None})

    def _write(self, fields: dict[str, Any]) -> None:
        text = json.dumps({"run_id": self.run_id, "attempt": self.attempt, "pid": os.getpid(),
                           "updated": time.time(), **fields})
        try:
            write_atomic(self.path, lambda file: file.write(text.encode()))
        except OSError:
            pass  # progress is for display only; the result file is what counts

    def _maybe_die(self, stage: str, iteration: int) -> None:
        if self.kill_at is not None and stage == self.kill_at[0] and iteration >= self.kill_at[1]:
            self.log(f"test hook: killing this worker (pid {os.getpid()}) at {stage} iteration {iteration}")
            os.kill(os.getpid(), signal.SIGKILL)


def _parse_kill_at(text: str | None) -> tuple[str, int] | None:
    """``"fit:3"`` → ("fit", 3); None or malformed → None."""
    if not text or ":" not in text:
        return None
    stage, _, iteration = text.rpartition(":")
    return (stage, int(iteration)) if iteration.isdigit() else None
