"""``pina-studio batch``: many recordings on a local Ray, one failing alone, a killed worker retried.

One batch runs for the whole module (Ray's start-up and the fits cost most of a minute on 2
cores): four recordings of 4 frames with the ``tiny`` preset, ``c`` corrupt, ``d`` an RGB-D image
folder, and ``b``'s first attempt killing its own worker (SIGKILL) at the first stage-2 iteration of its fit. Ray's
temporary files go to a short folder under /tmp (``RAY_TMPDIR``), and the command keeps its
authentication token in the environment (nothing under ``~/.ray``).
"""

import contextlib
import csv
import importlib.util
import io
import json
import os
from pathlib import Path

import pytest
from test_rgbd_folder import write_open3d

from app.batch_plan import BatchInputError, BatchJob, BatchSettings, find_recordings, plan_batch
from app.cli import main

needs_ray = pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                               reason='Ray is not installed (pip install -e ".[batch]")')
FLAGS = ["--preset", "tiny", "--resolution", "32", "--eval-frames", "1", "--eval-resolution", "32",
         "--motion", "walk_in_place", "--no-keypoints", "--local-cpus", "2"]


def run_main(args: list[str]) -> tuple[int, str, str]:
    """``main(args)`` with its stdout and stderr captured."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(args)
    return code, out.getvalue(), err.getvalue()


def table(out: Path) -> dict[str, dict[str, str]]:
    with open(out / "batch.csv", newline="") as file:
        return {Path(row["recording"]).stem: row for row in csv.DictReader(file)}


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    """The recordings folder, the batch folder and (exit code, stdout, stderr) of the first run."""
    from capture.rgbd_folder import write_own_folder
    from capture.source import open_recording
    from capture.synthetic import write_synthetic_capture

    root = tmp_path_factory.mktemp("batch")
    recordings = root / "recordings"
    recordings.mkdir()
    for name, seed in (("a", 1), ("b", 2)):
        write_synthetic_capture(recordings / f"{name}.mkv", subject="body", motion="turn", num_frames=4, fps=15,
                                seed=seed, resolution=64)
    (recordings / "c.mkv").write_bytes(os.urandom(3000))  # corrupt: not Matroska
    with open_recording(recordings / "a.mkv") as recording:
        write_own_folder(recordings / "d", recording.calibration, list(recording), fps=recording.fps)
    ray_tmp = Path("/tmp") / f"ray-{root.name}-{os.getpid()}"  # short: Ray's socket paths must stay < 108 bytes
    token = Path.home() / ".ray" / "auth_token"
    token_before = token.stat().st_mtime_ns if token.exists() else None
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("RAY_TMPDIR", str(ray_tmp))
        patch.setenv("PINA_BATCH_KILL_AT", "b:fit:1")
        first = run_main(["batch", str(recordings), "--out", str(root / "out"), *FLAGS])
    yield {"recordings": recordings, "out": root / "out", "first": first, "ray_tmp": ray_tmp,
           "token_before": token_before}
    import shutil

    shutil.rmtree(ray_tmp, ignore_errors=True)


@needs_ray
def test_three_avatars_are_written_and_the_corrupt_recording_fails_alone(batch):
    import pygltflib

    code, stdout, _ = batch["first"]
    assert code == 2, "a recording that cannot be read is a bad argument"
    assert "3 of 4 recordings done, 1 failed:" in stdout
    rows = table(batch["out"])
    assert [rows[name]["status"] for name in "abcd"] == ["done", "done", "failed", "done"]
    assert rows["c"]["attempts"] == "0", "no task started for a recording that cannot be opened"
    reason = rows["c"]["reason"]
    assert str(batch["recordings"] / "c.mkv") in reason and "not a Matroska" in reason, "the reader's one sentence"
    assert f"c: {reason}" in stdout
    for name in "abd":
        glb = pygltflib.GLTF2().load(rows[name]["glb"])
        assert len(glb.skins[0].joints) == 24 and glb.animations[0].name == "walk_in_place"
        assert Path(rows[name]["mesh"]).is_file()
        assert float(rows[name]["fit_s"]) > 0
    assert rows["a"]["iou"] != "" and rows["d"]["iou"] == "", "scored where an F_gt/ is beside the recording"
    document = json.loads((batch["out"] / "batch.json").read_text())
    assert [row["status"] for row in document["rows"]] == ["done", "done", "failed", "done"]
    assert not (batch["recordings"] / "a.poses.npz").exists(), "caches go to the batch folder, not the recordings'"


@needs_ray
def test_a_worker_killed_mid_fit_is_retried_and_its_fit_resumes(batch):
    rows = table(batch["out"])
    assert rows["b"]["attempts"] == "2" and rows["a"]["attempts"] == "1"
    assert rows["b"]["ran"].split() == ["fit", "mesh", "export", "quality"], "the retry skips the poses it had done"
    log = (batch["out"] / "b" / "batch.log").read_text()
    assert "killing this worker" in log
    assert "resuming the fit from" in log and "stage fit, iteration 1 of 2" in log


@needs_ray
def test_ray_leaves_no_process_and_no_file_outside_tmp(batch):
    import psutil
    import ray

    assert not ray.is_initialized()
    leftover = [p.pid for p in psutil.process_iter(["cmdline"])
                if p.pid != os.getpid() and str(batch["ray_tmp"]) in " ".join(p.info["cmdline"] or [])]
    assert leftover == [], "every Ray process has ended"
    token = Path.home() / ".ray" / "auth_token"
    assert (token.stat().st_mtime_ns if token.exists() else None) == batch["token_before"], "nothing under ~/.ray"


@needs_ray
def test_a_rerun_does_nothing(batch, monkeypatch):
    import app.batch

    def no_ray(*args, **kwargs):
        raise AssertionError("a rerun with nothing to do starts no Ray")

    monkeypatch.setattr(app.batch, "ray_session", no_ray)
    glb = batch["out"] / "a" / "avatar.glb"
    written = glb.stat().st_mtime_ns
    code, stdout, _ = run_main(["batch", str(batch["recordings"]), "--out", str(batch["out"]), *FLAGS])
    assert code == 0 and "c: " in stdout and "earlier run's failure" in stdout, \
        "the unchanged corrupt recording is not retried, and still reported; this run failed nothing"
    (batch["recordings"] / "c.mkv").unlink()
    code, stdout, _ = run_main(["batch", str(batch["recordings"]), "--out", str(batch["out"]), *FLAGS])
    assert code == 0 and "3 of 3 recordings done." in stdout
    assert glb.stat().st_mtime_ns == written
    assert [row["ran"] for row in table(batch["out"]).values()] == ["", "", ""]


def test_a_batch_without_ray_says_how_to_install_it(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray → ImportError
    write_open3d(tmp_path / "x")
    code, _, stderr = run_main(["batch", str(tmp_path / "x"), "--out", str(tmp_path / "out")])
    assert code == 2 and "Traceback" not in stderr
    assert 'pip install -e ".[batch]"' in stderr and len(stderr.strip().splitlines()) == 1


def test_recordings_that_would_share_a_folder_are_refused(tmp_path):
    for folder in ("one", "two"):
        (tmp_path / folder).mkdir()
        (tmp_path / folder / "take.mkv").write_bytes(b"x")
    with pytest.raises(BatchInputError, match="would both be written to"):
        plan_batch([tmp_path / "one", tmp_path / "two"], tmp_path / "out", BatchSettings())
    code, _, stderr = run_main(["batch", str(tmp_path / "one"), str(tmp_path / "two" / "take.mkv"),
                                "--out", str(tmp_path / "out")])
    assert code == 2 and "rename one" in stderr and len(stderr.strip().splitlines()) == 1
    (tmp_path / "empty").mkdir()
    code, _, stderr = run_main(["batch", str(tmp_path / "empty"), "--out", str(tmp_path / "out")])
    assert code == 2 and "holds no recording (.mkv, .bag or RGB-D image folder)" in stderr


def test_a_batch_takes_every_kind_of_recording_that_open_recording_reads(tmp_path):
    for name in ("b.bag", "a.mkv", "notes.txt"):
        (tmp_path / name).write_bytes(b"x")
    write_open3d(tmp_path / "c.v2")
    (tmp_path / "misc").mkdir()
    assert [path.name for path in find_recordings([tmp_path])] == ["a.mkv", "b.bag", "c.v2"], \
        "recording files and RGB-D folders; not other files, nor folders that hold no sequence"
    with pytest.raises(BatchInputError, match="holds no recording"):
        find_recordings([tmp_path / "c.v2" / "depth"])  # an Open3D folder's depth/ images
    jobs = plan_batch([tmp_path / "b.bag", tmp_path / "c.v2" / "camera_intrinsic.json"], tmp_path / "out",
                      BatchSettings())
    assert [(job.name, job.recording.name) for job in jobs] == [("b", "b.bag"), ("c.v2", "c.v2")]


def test_a_recording_that_cannot_be_read_is_one_sentence_and_exit_2(tmp_path, monkeypatch):
    """It is refused before any task (no Ray is needed for it), its row says why, and a rerun
    skips it while it is unchanged."""
    import sys

    from app.batch_plan import reject_unreadable

    monkeypatch.setitem(sys.modules, "ray", None)  # nothing here may need Ray
    (tmp_path / "notes.txt").write_text("not a recording")
    write_open3d(tmp_path / "seq")
    (tmp_path / "seq" / "camera_intrinsic.json").unlink()
    code, stdout, stderr = run_main(["batch", str(tmp_path / "notes.txt"), str(tmp_path / "seq"),
                                     "--out", str(tmp_path / "out")])
    assert code == 2 and "Traceback" not in stdout + stderr
    assert "0 of 2 recordings done, 2 failed:" in stdout
    rows = table(tmp_path / "out")
    assert "notes.txt is not" in rows["notes"]["reason"] and "camera_intrinsic.json" in rows["seq"]["reason"]
    jobs = plan_batch([tmp_path / "notes.txt"], tmp_path / "out", BatchSettings())
    assert reject_unreadable(jobs) == [], "unchanged: its saved failure stands"
    code, stdout, _ = run_main(["batch", str(tmp_path / "notes.txt"), "--out", str(tmp_path / "out")])
    assert code == 0 and "earlier run's failure" in stdout


def test_new_motions_export_again_without_refitting(tmp_path):
    """What a rerun skips, read from DIR/<name>/result.json alone (no fit needed to check it)."""
    from app.batch_plan import (
        STAGES,
        RecordingResult,
        needs_work,
        output_paths,
        recording_stamp,
        save_result,
        stage_done,
        stage_keys,
    )

    (tmp_path / "take.mkv").write_bytes(b"a recording")
    job = plan_batch([tmp_path / "take.mkv"], tmp_path / "out", BatchSettings(preset="fast"))[0]
    assert needs_work(job)[0], "nothing done yet"
    keys = stage_keys(job, recording_stamp(job.recording))
    for path in (output_paths(job)["avatar"] / "avatar.pt", output_paths(job)["mesh"], output_paths(job)["glb"]):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"x")
    save_result(job, RecordingResult(str(job.recording), job.name, status="done", preset="fast",
                                     stages={stage: {"seconds": 1.0, "key": keys[stage]} for stage in STAGES}))
    assert not needs_work(job)[0], "every stage done with the same inputs"
    again = plan_batch([tmp_path / "take.mkv"], tmp_path / "out", BatchSettings(preset="fast", motions=("squat",)))[0]
    saved = needs_work(again)[1]
    new_keys = stage_keys(again, recording_stamp(again.recording))
    assert needs_work(again)[0]
    assert [stage_done(again, saved, stage, new_keys) for stage in STAGES] == [True, True, True, False, True]
    output_paths(job)["glb"].unlink()
    assert needs_work(job)[0], "a deleted output is made again"


def test_progress_into_a_log_prints_a_line_per_change_of_stage():
    from app.batch_plan import RecordingResult
    from app.batch_progress import BatchView

    a, b = (BatchJob(Path(f"/r/{n}.mkv"), Path(f"/o/{n}"), BatchSettings()) for n in "ab")
    stream = io.StringIO()
    view = BatchView([a, b], stream=stream)
    fit = {"stage": "fit", "iteration": 10, "total": 500, "eta_s": 125.0, "attempt": 2}
    view.show({}, {"a": fit, "b": None})
    view.show({}, {"a": {**fit, "iteration": 20}, "b": None})
    view.show({"a": RecordingResult("/r/a.mkv", "a", status="failed", reason="It is broken.")}, {"b": None})
    lines = stream.getvalue().splitlines()
    assert lines[0].split() == ["a", "fit", "10/500", "ETA", "2:05", "(attempt", "2)"]
    assert lines[1].split() == ["b", "queued"]
    assert lines[2].split()[:3] == ["a", "failed:", "It"] and "1/2 finished (1 failed)" in lines[3]
    assert len(lines) == 4, "an iteration alone prints nothing"


def test_the_batch_modules_import_neither_ray_nor_torch():
    """Planning, the table and a finished batch's rerun need neither (Ray is imported when a task runs)."""
    import subprocess
    import sys

    code = ("import sys, app.batch, app.batch_plan, app.batch_progress, app.batch_work; "
            "print(sorted({'ray', 'torch'} & set(sys.modules)))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"
