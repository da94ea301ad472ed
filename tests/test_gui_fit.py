"""The window's Fit side: preset, folder, Fit/Resume/Cancel, stage bars, loss curves, the mesh.

The fit models (no Qt) are checked on hand-made reports; the window tests drive the real
MainWindow (offscreen, the Open3D viewport rendering through EGL) through a ``tiny`` fit
of a 4-frame synthetic recording with a 32-cell mesh. Fixtures: tests/conftest_gui.py.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import numpy as np
import pytest
from conftest_gui import no_leftover_workers, studio_settings, window  # noqa: F401 (fixtures)

from app.models import (
    FitFolderState,
    FitMonitor,
    canonical_to_view,
    default_avatar_folder,
    fit_folder_state,
    fit_stages,
)
from app.workers import ProgressMailbox
from core.files import CANONICAL_MESH, CHECKPOINT, DRAFT_FOLDER, REFINED_POSES
from core.fit.loop import FitProgress

FIT_TIMEOUT_MS = 300_000  # the first fit in a process builds the body model and fits the poses


def _progress(stage: str, iteration: int, total: int, elapsed_s: float, eta_s: float = math.nan,
              **losses: float) -> FitProgress:
    return FitProgress(stage, iteration, total, losses, elapsed_s, eta_s)


@pytest.fixture(scope="session")
def fit_recording_path(tmp_path_factory) -> Path:
    """A 4-frame synthetic recording of the plain body turning (its caches shared by the tests)."""
    from capture.synthetic import write_synthetic_capture

    path = tmp_path_factory.mktemp("gui-fit") / "turn.mkv"
    write_synthetic_capture(path, subject="body", motion="turn", num_frames=4)
    return path


@pytest.fixture
def fit_window(window, qtbot, studio_settings, fit_recording_path, tmp_path):
    """The window replaying the 4-frame recording, set for ``tiny`` fits into ``tmp_path/avatar``."""
    studio_settings.preset, studio_settings.mesh_resolution = "tiny", 32
    studio_settings.preview_every, studio_settings.preview_resolution = 25, 32
    window.fit_panel.set_presets(["fast", "standard", "best"], "tiny")
    with qtbot.waitSignal(window.recording_opened, timeout=FIT_TIMEOUT_MS):
        window.open_recording(fit_recording_path)
    window.fit_panel.set_folder(tmp_path / "avatar")
    window.fit_panel.folder_changed.emit(str(tmp_path / "avatar"))
    return window


# ---------------------------------------------------------------------- models (no Qt)
def test_monitor_fills_stage_bars_and_continues_loss_steps_after_pretraining():
    monitor = FitMonitor(stage_iterations={"pretrain": 2, "fit": 3}, names=fit_stages(draft=False))
    monitor.add(_progress("poses", 1, 4, elapsed_s=1.0))
    assert monitor.stages["poses"].eta_s == pytest.approx(3.0)  # 1 s a frame, 3 frames left
    monitor.add(_progress("preprocess", 2, 4, elapsed_s=5.0))
    assert monitor.stages["poses"].fraction == 1.0          # a later stage began
    assert monitor.stages["preprocess"].eta_s == pytest.approx(4.0)   # (5 - 1) s / 2 × 2
    monitor.add(_progress("pretrain", 2, 2, elapsed_s=0.2, eta_s=9.0, off=0.5))
    monitor.add(_progress("fit", 1, 3, elapsed_s=0.4, eta_s=6.0, sdf=0.1, off=0.4))
    assert monitor.losses == {"off": [(2, 0.5), (3, 0.4)], "sdf": [(3, 0.1)]}
    assert monitor.stages["fit"].label("fit") == "Fit 1 / 3   ETA 0:06"
    monitor.add(_progress("done", 0, 0, elapsed_s=0.5, eta_s=0.0))   # the fit loop's own end
    assert monitor.stages["fit"].label("fit") == "Fit done" and monitor.stages["mesh"].label("mesh") == "Mesh"
    monitor.finish()
    assert all(stage.fraction == 1.0 for stage in monitor.stages.values())
    assert "draft" not in monitor.stages  # a fit without a draft has no draft bars


def test_monitor_of_a_fit_with_a_draft_shows_the_draft_and_the_refinement_in_order():
    monitor = FitMonitor(stage_iterations={"pretrain": 2, "fit": 3}, names=fit_stages(draft=True))
    monitor.add(_progress("draft", 3, 6, elapsed_s=1.0, eta_s=2.0))
    assert monitor.stages["preprocess"].fraction == 1.0
    assert monitor.stages["draft"].label("draft") == "Draft 3 / 6   ETA 0:02"
    monitor.add(_progress("refine", 1, 4, elapsed_s=2.0))
    assert monitor.stages["draft"].fraction == 1.0 and monitor.stages["pretrain"].fraction == 0.0
    monitor.add(_progress("pretrain", 1, 2, elapsed_s=3.0, eta_s=5.0, off=0.5))
    assert monitor.stages["refine"].fraction == 1.0 and monitor.losses == {"off": [(1, 0.5)]}


def test_monitor_of_a_fit_with_a_polish_shows_it_after_the_fit_and_continues_the_loss_steps():
    assert "polish" not in fit_stages(draft=True)
    monitor = FitMonitor(stage_iterations={"pretrain": 2, "fit": 3, "polish": 4},
                         names=fit_stages(draft=False, polish=True))
    assert monitor.names[-4:] == ("fit", "polish", "mesh", "texture")
    monitor.add(_progress("fit", 3, 3, elapsed_s=1.0, eta_s=2.0, sdf=0.2))
    monitor.add(_progress("polish", 1, 4, elapsed_s=2.0, eta_s=1.0, sdf=0.1))
    assert monitor.stages["fit"].fraction == 1.0
    assert monitor.stages["polish"].label("polish") == "Polish poses 1 / 4   ETA 0:01"
    assert monitor.losses == {"sdf": [(5, 0.2), (6, 0.1)]}  # after 2 pretraining and 3 fitting iterations


def test_folder_state_decides_fit_resume_or_refit(tmp_path):
    assert default_avatar_folder(tmp_path / "take.mkv") == tmp_path / "take_avatar"
    assert fit_folder_state(tmp_path) is FitFolderState.NEW
    (tmp_path / DRAFT_FOLDER).mkdir()
    (tmp_path / DRAFT_FOLDER / CHECKPOINT).write_bytes(b"x")  # a draft fit was interrupted
    assert fit_folder_state(tmp_path) is FitFolderState.RESUMABLE
    (tmp_path / DRAFT_FOLDER / CHECKPOINT).unlink()
    (tmp_path / REFINED_POSES).write_bytes(b"x")  # the fit after the draft had not begun
    assert fit_folder_state(tmp_path) is FitFolderState.RESUMABLE
    checkpoint = tmp_path / CHECKPOINT
    checkpoint.write_bytes(b"x")
    assert fit_folder_state(tmp_path) is FitFolderState.RESUMABLE
    (tmp_path / CANONICAL_MESH).write_bytes(b"x")
    os.utime(checkpoint, ns=(0, 0))
    assert fit_folder_state(tmp_path).value == "Refit"


def test_the_models_need_no_torch_and_the_view_frame_agrees_with_core():
    import subprocess
    import sys

    code = "import sys, app.models; print('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() \
        == "False", "the window reads an avatar folder without loading the fit"
    # canonical y up, facing +z → the viewport's image-down y, the avatar facing the viewer (−z)
    assert canonical_to_view(np.array([[0.1, 1.0, 0.2]])).tolist() == [[0.1, -1.0, -0.2]]


def test_mailbox_keeps_every_report_but_throttles_signals():
    mailbox = ProgressMailbox(min_interval_s=0.05)
    assert mailbox.put(0, "fit", now_s=0.0) is True
    assert [mailbox.put(i, "fit", now_s=i * 0.01) for i in range(1, 8)] == [False] * 7  # still unanswered
    assert mailbox.take_all() == list(range(8))
    assert mailbox.put(8, "fit", now_s=0.08) is True                   # answered, 50 ms on
    mailbox.take_all()
    assert mailbox.put(9, "fit", now_s=0.11) is False                  # answered, but too soon
    assert mailbox.put(10, "mesh", now_s=0.111) is True                # a new stage shows at once
    assert mailbox.take_all() == [9, 10]


# ---------------------------------------------------------------------- window
def _variance(image: np.ndarray | None) -> float:
    assert image is not None, "the viewport rendered nothing"
    return float(image.astype(np.float32).var())


def test_fit_cancel_resume_then_the_mesh_appears(fit_window, qtbot, tmp_path):
    """Fit through the window, cancel it mid-pretraining, Resume to the end: curves, live meshes
    every 25 iterations, the final mesh."""
    from core.fit.config import PRESETS

    window, panel = fit_window, fit_window.fit_panel
    assert panel.fit_button.isEnabled() and panel.fit_button.text() == "Fit"
    assert not panel.cancel_button.isEnabled()
    config = dataclasses.replace(PRESETS["tiny"], pretrain_iterations=100)
    at_cancel: list[int] = []

    def cancel_after_a_few_iterations() -> None:
        if not window.fit_cancelling and window.fit_monitor.stages["pretrain"].done >= 3:
            window.cancel_fit()  # redraws the panel (fit_progressed again) with every report so far
            at_cancel.append(window.fit_monitor.stages["pretrain"].done)

    window.fit_progressed.connect(cancel_after_a_few_iterations)
    with qtbot.waitSignal(window.fit_stopped, timeout=FIT_TIMEOUT_MS) as stopped:
        window.start_fit(config)
        assert window.fit_is_running() and panel.cancel_button.isEnabled() and not panel.fit_button.isEnabled()
    window.fit_progressed.disconnect(cancel_after_a_few_iterations)
    assert stopped.args == [True]
    stopped_at = window.fit_monitor.stages["pretrain"].done
    assert at_cancel and stopped_at <= at_cancel[0] + 1 < 100            # within one iteration
    assert panel.fit_button.isEnabled() and panel.fit_button.text() == "Resume"
    assert not window.banner.isVisible()

    live_meshes: list[int] = []  # the iteration of the fit at each live mesh
    window.fit_mesh_updated.connect(lambda: live_meshes.append(window.fit_monitor.stages["pretrain"].done))
    with qtbot.waitSignal(window.fit_finished, timeout=FIT_TIMEOUT_MS) as finished:
        window.start_fit(config)
    qtbot.waitUntil(lambda: not window.fit_is_running(), timeout=FIT_TIMEOUT_MS)
    assert len(live_meshes) >= 2 and live_meshes[0] < 100               # meshes came during the fit, not at its end
    result = finished.args[0]
    assert result.folder == tmp_path / "avatar" and (result.folder / CANONICAL_MESH).exists()
    curves = window.fit_monitor.losses
    assert curves["off"][0][0] == stopped_at + 1                          # resumed, not restarted
    assert {"sdf", "normal", "off", "eikonal"} <= set(curves)
    assert all(count > 0 for count in panel.curve_points().values()) and "sdf" in panel.curve_points()
    assert all(bar.value() == bar.maximum() for name, bar in panel.bars.items() if name in window.fit_monitor.stages)
    assert not panel.bars["draft"].isVisibleTo(panel) and panel.bars["fit"].isVisibleTo(panel)  # tiny has no draft
    assert _variance(window.viewport.rendered_image()) > 50.0           # the mesh is drawn
    assert panel.fit_button.text() == "Refit"


def test_a_fit_with_a_draft_shows_and_fills_its_draft_and_refinement_bars(fit_window, qtbot):
    from core.fit.config import PRESETS

    window, panel = fit_window, fit_window.fit_panel
    with qtbot.waitSignal(window.fit_finished, timeout=FIT_TIMEOUT_MS):
        window.start_fit(dataclasses.replace(PRESETS["tiny"], draft_iterations=2))
    qtbot.waitUntil(lambda: not window.fit_is_running(), timeout=FIT_TIMEOUT_MS)
    assert panel.bars["draft"].isVisibleTo(panel) and panel.bars["refine"].isVisibleTo(panel)
    assert not panel.bars["polish"].isVisibleTo(panel)  # tiny has no polish
    assert all(bar.value() == bar.maximum() for bar in panel.bars.values() if bar.isVisibleTo(panel))
    assert panel.bars["refine"].format() == "Refine poses done"


@pytest.mark.parametrize("error_type", ["FitError", "CaptureError"])
def test_a_failing_fit_shows_its_sentence_in_the_banner(fit_window, qtbot, monkeypatch, error_type):
    import core.pipeline
    from capture.frames import CaptureError
    from core.fit.loop import FitError

    sentence = "The fit diverged four times at step 12; try the fast preset or record again with more light."
    error = {"FitError": FitError, "CaptureError": CaptureError}[error_type](sentence)

    def failing_fit(*args, **kwargs):
        kwargs["report"](_progress("preprocess", 1, 4, elapsed_s=0.1))
        raise error

    monkeypatch.setattr(core.pipeline, "fit_recording", failing_fit)
    with qtbot.waitSignal(fit_window.error_shown, timeout=FIT_TIMEOUT_MS) as shown:
        fit_window.fit_panel.fit_button.click()
    assert shown.args == [sentence]
    assert fit_window.banner.isVisible() and fit_window.banner.text.text() == sentence
    qtbot.waitUntil(lambda: not fit_window.fit_is_running(), timeout=FIT_TIMEOUT_MS)
    assert fit_window.fit_panel.fit_button.isEnabled() and fit_window.fit_panel.fit_button.text() == "Fit"
    assert fit_window.fit_monitor.stages["preprocess"].done == 1


def test_fit_needs_an_open_recording(window):
    assert not window.fit_panel.fit_button.isEnabled()
    window.start_fit()
    assert not window.fit_is_running()
