"""Batch fitting without the engine: which recordings, where their outputs go, what is done, the table.

``pina-studio batch`` fits many recordings, one task each, on Ray (:mod:`app.batch`). Everything
that does not need Ray lives here, so that a rerun whose work is all done, a bad argument and
the results table are answered without importing it (or torch):

* :func:`plan_batch` turns ``RECORDING… | FOLDER`` into one :class:`BatchJob` per recording,
  each with its own output folder ``DIR/<recording stem>/``;
* each task keeps its :class:`RecordingResult` in ``DIR/<stem>/result.json`` (written after
  every stage); :func:`needs_work` reads it back to tell what a rerun can skip;
* :func:`write_table` writes ``DIR/batch.csv`` and ``DIR/batch.json`` (one row per recording),
  rewritten as results come in.

Outputs live in a folder every worker can reach (a shared filesystem on a cluster): the tasks
write there directly and the driver reads their progress (``DIR/<stem>/status.json``) there.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from core.files import write_atomic

RESULT_FILE = "result.json"  # DIR/<stem>/result.json: the recording's RecordingResult
STATUS_FILE = "status.json"  # DIR/<stem>/status.json: the running task's stage, iteration and ETA
ATTEMPTS_FILE = "attempts.json"  # DIR/<stem>/attempts.json: tasks started for one batch run
LOG_FILE = "batch.log"  # DIR/<stem>/batch.log: stages, the fit's notices, errors with tracebacks
TABLE_CSV, TABLE_JSON = "batch.csv", "batch.json"
AVATAR_FOLDER, GLB_FILE = "avatar", "avatar.glb"
STAGES = ("poses", "fit", "mesh", "export", "quality")  # the order a task runs them (texture: see app.batch_work)


class BatchInputError(Exception):
    """The recordings or options of a batch cannot be used as given; one sentence saying what to pass."""


@dataclass(frozen=True)
class BatchSettings:
    """What every task of a batch does: the fit preset, the clips exported, grid sizes, resources.

    ``motions``: shipped motion names or absolute motion-file paths, one glTF clip each;
    ``resolution``: grid cells per axis of the canonical mesh and the exported glTF;
    ``eval_frames``/``eval_resolution``: the quality check against a synthetic ground truth;
    ``cpus_per_fit``/``gpus_per_fit``: each task's resource request (a GPU task fits on ``cuda``);
    ``keypoints``: the pose tracker uses the colour frames' 2-D keypoints (False: depth alone). Poses
    already saved for a recording are reused either way, as ``pina-studio poses`` reuses them.
    """

    preset: str = "fast"
    motions: tuple[str, ...] = ()
    resolution: int = 256
    eval_frames: int = 10
    eval_resolution: int = 128
    cpus_per_fit: float = 1.0
    gpus_per_fit: float = 0.0
    keypoints: bool = True

    @property
    def device(self) -> str:
        return "cuda" if self.gpus_per_fit > 0 else "cpu"


@dataclass(frozen=True)
class BatchJob:
    """One recording of a batch: its file (absolute), its output folder ``DIR/<stem>/``, the settings."""

    recording: Path
    folder: Path
    settings: BatchSettings

    @property
    def name(self) -> str:
        return self.folder.name


@dataclass
class RecordingResult:
    """What one recording's task did (``DIR/<stem>/result.json``, a row of the batch table).

    ``status``: ``queued``, ``running``, ``done``, ``failed`` (or ``interrupted``, only in the table
    of a run stopped by Ctrl-C); ``reason``: the failure's one sentence; ``kind``: ``input`` (bad
    input: a rerun skips it while the recording is unchanged), ``internal`` (a bug, its traceback
    in ``batch.log``) or ``worker`` (the worker died more often than Ray retries); ``attempts``:
    tasks started for it in the run that wrote this (2 or more: Ray retried a dead worker); ``stages``: per
    stage ``{"seconds", "key"}`` of the run that did it;
    ``ran``: the stages run by the last run (none: all were done); ``quality``: IoU,
    Chamfer-L2 (cm), normal consistency and volume ratio where the recording has a ground truth;
    ``outputs``: the avatar folder, canonical mesh and glTF paths; ``peak_rss_mb``: the peak resident
    memory (MiB) of the task's process so far (Ray may have run other tasks in it before).
    """

    recording: str
    name: str
    status: str = "queued"
    reason: str = ""
    kind: str = ""
    preset: str = ""
    attempts: int = 0
    run_id: str = ""
    recording_stamp: list[int] = field(default_factory=list)
    stages: dict[str, dict[str, Any]] = field(default_factory=dict)
    ran: list[str] = field(default_factory=list)
    quality: dict[str, float] = field(default_factory=dict)
    outputs: dict[str, str] = field(default_factory=dict)
    peak_rss_mb: float = float("nan")

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> RecordingResult:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{key: value for key, value in data.items() if key in names})


# ---------------------------------------------------------------------- planning
def find_recordings(inputs: Sequence[Path]) -> list[Path]:
    """The recordings named by ``inputs``, absolute, in the order given: a file or an RGB-D image
    folder as it is (what :func:`capture.source.open_recording` takes; whether it reads is checked by
    :func:`reject_unreadable`), a folder of recordings as its ``.mkv``/``.bag`` files and RGB-D
    subfolders sorted by name (:func:`capture.source.recordings_in`, not deeper)."""
    from capture.source import is_rgbd_folder, recording_path, recordings_in

    found: list[Path] = []
    for path in inputs:
        path = recording_path(Path(path).expanduser().absolute())
        if not path.exists():
            raise BatchInputError(f"The recording {path} does not exist.")
        if path.is_dir() and not is_rgbd_folder(path):
            inside = recordings_in(path)
            if not inside:
                raise BatchInputError(f"The folder {path} holds no recording (.mkv, .bag or RGB-D image folder); "
                                      "give recordings or a folder of them.")
            found.extend(inside)
        else:
            found.append(path)
    return list(dict.fromkeys(found))


def recording_name(path: Path) -> str:
    """A recording's name in the batch: a file's stem, a folder's name."""
    return path.name if path.is_dir() else path.stem


def plan_batch(inputs: Sequence[Path], out: Path, settings: BatchSettings) -> list[BatchJob]:
    """One job per recording, each writing into ``out/<recording name>/``.

    Two recordings with the same name would share a folder: that is a BatchInputError naming
    both, as is an empty selection."""
    recordings = find_recordings(inputs)
    if not recordings:
        raise BatchInputError("No recording was given; name .mkv or .bag files, RGB-D image folders "
                              "or a folder of them.")
    by_name: dict[str, Path] = {}
    out = Path(out).expanduser().absolute()
    for recording in recordings:
        name = recording_name(recording)
        if name in by_name:
            raise BatchInputError(f"{by_name[name]} and {recording} would both be written to "
                                  f"{out / name}; rename one or run them in separate batches.")
        by_name[name] = recording
    return [BatchJob(recording, out / name, settings) for name, recording in by_name.items()]


def reject_unreadable(jobs: Sequence[BatchJob]) -> list[RecordingResult]:
    """Open each job that needs work with :func:`capture.source.open_recording`; one it cannot read
    gets a failed result (its one sentence, kind ``input``, saved as its task would save it) and is
    returned, so no task starts for it and a rerun skips it while it is unchanged."""
    from capture.frames import CaptureError
    from capture.source import open_recording

    rejected = []
    for job in jobs:
        if not needs_work(job)[0]:
            continue
        try:
            open_recording(job.recording).close()
        except (CaptureError, OSError) as error:
            reason = str(error) if isinstance(error, CaptureError) else f"{job.recording} cannot be read ({error})."
            result = RecordingResult(str(job.recording), job.name, status="failed", reason=reason, kind="input",
                                     preset=job.settings.preset, recording_stamp=recording_stamp(job.recording))
            save_result(job, result)
            rejected.append(result)
    return rejected


def recording_stamp(path: Path) -> list[int]:
    """[size in bytes, newest modification time in ns] of a recording (a folder's over its files):
    a changed recording is refitted."""
    from capture.source import recording_stamp as stamp

    return list(stamp(path))


# whose output each reads
STAGE_INPUTS = {"poses": None, "fit": "poses", "mesh": "fit", "export": "mesh", "quality": "fit"}


def stage_keys(job: BatchJob, stamp: Sequence[int]) -> dict[str, str]:
    """A short key per stage of what decides its output, including the key of the stage whose
    output it reads (:data:`STAGE_INPUTS`), so that a refitted avatar is meshed, exported and
    scored again, while new motions only re-export. A stage whose saved key matches is skipped."""
    s = job.settings
    parts = {"poses": [list(stamp)], "fit": [s.preset], "mesh": [s.resolution],
             "export": [list(s.motions), s.resolution], "quality": [s.eval_frames, s.eval_resolution]}
    keys: dict[str, str] = {}
    for stage in STAGES:
        source = STAGE_INPUTS[stage]
        before = keys[source] if source else ""
        keys[stage] = hashlib.sha256(json.dumps([before, parts[stage]]).encode()).hexdigest()[:16]
    return keys


def load_result(job: BatchJob) -> RecordingResult | None:
    """The result saved by an earlier task of ``job``'s recording, or None (none, or unreadable)."""
    try:
        return RecordingResult.from_json(json.loads((job.folder / RESULT_FILE).read_text()))
    except (OSError, ValueError, TypeError):
        return None


def save_result(job: BatchJob, result: RecordingResult) -> None:
    """Write ``result`` to ``DIR/<stem>/result.json`` (atomically)."""
    job.folder.mkdir(parents=True, exist_ok=True)
    text = json.dumps(result.to_json(), indent=2, default=_plain)
    write_atomic(job.folder / RESULT_FILE, lambda file: file.write(text.encode()))


def output_paths(job: BatchJob) -> dict[str, Path]:
    """Where a job's outputs go: the avatar folder, its canonical mesh, the rigged glTF."""
    avatar = job.folder / AVATAR_FOLDER
    return {"avatar": avatar, "mesh": avatar / "canonical.ply", "glb": job.folder / GLB_FILE}


def stage_outputs(job: BatchJob, stage: str) -> list[Path]:
    """The files a finished ``stage`` leaves (poses: a cache the fit checks itself; quality: figures only)."""
    paths = output_paths(job)
    return {"poses": [], "fit": [paths["avatar"] / "avatar.pt"], "mesh": [paths["mesh"]], "export": [paths["glb"]],
            "quality": []}[stage]


def stage_done(job: BatchJob, result: RecordingResult | None, stage: str, keys: dict[str, str]) -> bool:
    """Whether ``result`` records ``stage`` finished with the same key and its files are still there."""
    if result is None or result.stages.get(stage, {}).get("key") != keys[stage]:
        return False
    return all(path.is_file() for path in stage_outputs(job, stage))


def needs_work(job: BatchJob) -> tuple[bool, RecordingResult | None]:
    """(whether a task must run for ``job``, its saved result). No task runs for a recording whose
    every stage is done, nor for one that failed as bad input and has not changed since."""
    result = load_result(job)
    if result is None or not job.recording.exists():
        return True, result
    stamp = recording_stamp(job.recording)
    if result.status == "failed" and result.kind == "input" and result.recording_stamp == stamp:
        return False, result
    keys = stage_keys(job, stamp)
    if result.status != "done" or result.preset != job.settings.preset:
        return True, result
    return not all(stage_done(job, result, stage, keys) for stage in STAGES), result


# ---------------------------------------------------------------------- the table
COLUMNS = ("recording", "status", "reason", "preset", "attempts", "ran", *(f"{stage}_s" for stage in STAGES),
           "total_s", "iou", "chamfer_l2_cm", "normal_consistency", "volume_ratio", "avatar", "mesh", "glb",
           "peak_rss_mb")


def table_row(result: RecordingResult) -> dict[str, Any]:
    """``result`` as one flat row of :data:`COLUMNS` (seconds per stage of the run that did it)."""
    seconds = {f"{stage}_s": result.stages.get(stage, {}).get("seconds") for stage in STAGES}
    done = [value for value in seconds.values() if value is not None]
    return {"recording": result.recording, "status": result.status, "reason": result.reason,
            "preset": result.preset, "attempts": result.attempts, "ran": " ".join(result.ran), **seconds,
            "total_s": sum(done) if done else None,
            **{name: result.quality.get(name) for name in ("iou", "chamfer_l2_cm", "normal_consistency",
                                                             "volume_ratio")},
            **{name: result.outputs.get(name, "") for name in ("avatar", "mesh", "glb")},
            "peak_rss_mb": result.peak_rss_mb}


def write_table(out: Path, results: Sequence[RecordingResult]) -> None:
    """Write ``out/batch.csv`` and ``out/batch.json`` (atomically, so a reader never sees half a table)."""
    rows = [table_row(result) for result in results]
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({key: _cell(value) for key, value in row.items()})
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / TABLE_CSV, lambda file: file.write(text.getvalue().encode()))
    document = json.dumps({"columns": list(COLUMNS), "rows": rows}, indent=2, default=_plain)
    write_atomic(out / TABLE_JSON, lambda file: file.write(document.encode()))


def _cell(value: Any) -> str:
    """A CSV cell: blank for missing or NaN, 3 decimals for floats."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return ""
    return f"{value:.3f}" if isinstance(value, float) else str(value)


def _plain(value: Any) -> Any:
    """JSON for what ``json`` cannot write itself (paths, numpy scalars)."""
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if hasattr(value, "item"):
        return value.item()
    raise TypeError(f"cannot write {type(value).__name__} as JSON")


def summary(results: Sequence[RecordingResult], unchanged: frozenset[str] | set[str] = frozenset()) -> str:
    """The closing lines: how many were fitted, and each failure with its reason (``unchanged``:
    names whose failure is an earlier run's, of a recording that has not changed since)."""
    done = [r for r in results if r.status == "done"]
    failed = [r for r in results if r.status != "done"]
    lines = [f"{len(done)} of {len(results)} recordings done" + (f", {len(failed)} failed:" if failed else ".")]
    lines += [f"  {r.name}: {r.reason or r.status}" + (" (an earlier run's failure; the recording has not changed)"
                                                      if r.name in unchanged else "") for r in failed]
    return "\n".join(lines)
