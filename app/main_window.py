"""PINA Studio's main window: pick a source, watch it live, record, replay, fit an avatar.

The window holds no maths: frames, clouds and recordings come from ``capture``/``core``
through the workers in :mod:`app.workers`, whose signals the window subscribes to. At
most one frame stream (live preview or replay) and one recorder run at a time; a new
source replaces the old one only after the old worker has stopped (a Kinect can be
opened once). One fit runs at a time (:class:`~app.workers.FitTask`, on the open
recording); its reports fold into a :class:`~app.models.FitMonitor` that the Fit panel
draws, and its canonical mesh replaces the live cloud in the viewport when it finishes.
Every worker error is shown in the red banner, the status bar and the log.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from PySide6.QtCore import Qt, QTimer, Signal
from PySide6.QtGui import QAction, QCloseEvent, QDragEnterEvent, QDropEvent, QKeySequence
from PySide6.QtWidgets import (QApplication, QFileDialog, QFrame, QHBoxLayout, QLabel, QMainWindow, QPushButton,
                               QSplitter, QTabWidget, QVBoxLayout, QWidget)

from app.models import (USER_PRESETS, Countdown, FitFolderState, FitMonitor, RateMeter, RecordingInfo,
                        RecordingProgress, ReplayState, SourceKind, canonical_to_view, default_avatar_folder,
                        fit_folder_state)
from app.settings import StudioSettings
from app.views.fit_panel import FitPanel
from app.views.images import ColorView, DepthView
from app.views.record_panel import RecordPanel
from app.views.replay_bar import ReplayBar
from app.views.source_panel import SourcePanel
from app.views.viewport import Open3DViewport
from app.workers import (CloudTask, FitResult, FitTask, FramePacket, FrameStream, RecordTask, ReplayTask,
                         SourceFactory, Task)
from capture.kinect import kinect_status
from capture.recording import RecordingSummary

if TYPE_CHECKING:  # core.fit loads torch: the fit worker imports it, the window never needs to
    from core.fit import FitConfig

log = logging.getLogger(__name__)

LIVE_SYNTHETIC_FRAMES = 90
"""Frames of the looping synthetic demo (one turn of the body)."""


def synthetic_factory(num_frames: int, fps: int) -> SourceFactory:
    """Opens the synthetic person (its body model builds in the worker thread)."""
    def open_source():
        from capture.synthetic import SyntheticSource

        return SyntheticSource(num_frames=num_frames, fps=fps, seed=0)
    return open_source


def kinect_factory(fps: int) -> SourceFactory:
    """Opens the first Azure Kinect in NFOV unbinned depth and 720p MJPG colour."""
    def open_source():
        from capture.kinect import KinectSource

        return KinectSource(fps=fps)
    return open_source


class ErrorBanner(QFrame):
    """A red strip above the views with the last error sentence and a dismiss button."""

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.setStyleSheet("ErrorBanner { background: #7a1f1f; } QLabel { color: white; }")
        self.text = QLabel()
        self.text.setWordWrap(True)
        self.text.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        dismiss = QPushButton("Dismiss")
        dismiss.clicked.connect(self.hide)
        layout = QHBoxLayout(self)
        layout.addWidget(self.text, 1)
        layout.addWidget(dismiss)
        self.hide()

    def show_message(self, message: str) -> None:
        self.text.setText(message)
        self.show()


class MainWindow(QMainWindow):
    """PINA Studio: capture and fit (Animate and Export join later).

    Signals for whoever drives the window (tests, the screenshot script, the bench):
    ``frame_shown(int)`` after a frame's images are on screen (its index), ``cloud_shown(int)``
    after its person cloud is in the viewport, ``recording_opened(object)``
    with a :class:`RecordingInfo`, ``recording_finished(object)`` with the
    :class:`~capture.recording.RecordingSummary`, ``fit_progressed()`` after the Fit panel
    redrew, ``fit_finished(object)`` with the :class:`~app.workers.FitResult` once its mesh
    is in the viewport, ``fit_stopped(bool)`` when the fit worker ended (True: cancelled),
    ``error_shown(str)``.
    """

    frame_shown = Signal(int)
    cloud_shown = Signal(int)
    recording_opened = Signal(object)
    recording_finished = Signal(object)
    fit_progressed = Signal()
    fit_finished = Signal(object)
    fit_stopped = Signal(bool)
    error_shown = Signal(str)

    def __init__(self, settings: StudioSettings | None = None) -> None:
        super().__init__()
        self.setWindowTitle("PINA Studio")
        self.setAcceptDrops(True)
        self.settings = settings or StudioSettings()
        self.source_kind = SourceKind.NONE
        self.replay_state = ReplayState()
        self.image_rate = RateMeter()
        self.cloud_rate = RateMeter()
        self._generation = 0
        self._stream: FrameStream | ReplayTask | None = None
        self._recorder: RecordTask | None = None
        self._after_stream_stops: Callable[[], None] | None = None
        self._countdown: Countdown | None = None
        self._countdown_timer = QTimer(self, interval=1000)
        self._countdown_timer.timeout.connect(self._on_countdown_tick)
        self._progress: RecordingProgress | None = None
        self._recording: Path | None = None  # the recording being replayed: what Fit fits
        self._fit: FitTask | None = None
        self._fit_monitor: FitMonitor | None = None
        self._fit_cancelled = False
        self._avatar_on_view = False  # the fitted mesh holds the viewport until the user asks for frames
        self._build_views()
        self._build_menus()
        self._restore_settings()
        self._clouds = CloudTask()
        self._clouds.packet_ready.connect(self._on_cloud_ready)
        self._clouds.errored.connect(self.show_error)
        self._clouds.start()

    # ------------------------------------------------------------------ construction
    def _build_views(self) -> None:
        available, reason = kinect_status()
        self.source_panel = SourcePanel(available, reason)
        self.record_panel = RecordPanel()
        self.fit_panel = FitPanel()
        self.color_view = ColorView()
        self.depth_view = DepthView()
        self.viewport = Open3DViewport()
        self.replay_bar = ReplayBar(self.replay_state)
        self.banner = ErrorBanner()
        self.fps_label = QLabel()
        self.statusBar().addPermanentWidget(self.fps_label)

        capture_tab = QWidget()
        capture_layout = QVBoxLayout(capture_tab)
        capture_layout.addWidget(self.source_panel)
        capture_layout.addWidget(self.record_panel)
        capture_layout.addStretch(1)
        self.side_tabs = QTabWidget()
        self.side_tabs.addTab(capture_tab, "Capture")
        self.side_tabs.addTab(self.fit_panel, "Fit")
        side = self.side_tabs
        side.setFixedWidth(340)
        images = QSplitter(Qt.Orientation.Vertical)
        images.addWidget(self.color_view)
        images.addWidget(self.depth_view)
        views = QSplitter(Qt.Orientation.Horizontal)
        views.addWidget(images)
        views.addWidget(self.viewport)
        views.setSizes([420, 640])
        centre = QWidget()
        centre_layout = QVBoxLayout(centre)
        centre_layout.addWidget(self.banner)
        centre_layout.addWidget(views, 1)
        centre_layout.addWidget(self.replay_bar)
        root = QWidget()
        root_layout = QHBoxLayout(root)
        root_layout.addWidget(side)
        root_layout.addWidget(centre, 1)
        self.setCentralWidget(root)

        self.source_panel.synthetic_requested.connect(self.start_synthetic)
        self.source_panel.kinect_requested.connect(self.start_kinect)
        self.source_panel.open_requested.connect(self.choose_recording)
        self.source_panel.recent_requested.connect(self.open_recording)
        self.record_panel.record_requested.connect(self.start_recording)
        self.record_panel.stop_requested.connect(self.stop_recording)
        self.replay_bar.seek_requested.connect(self._on_seek_requested)
        self.replay_bar.play_requested.connect(self._on_play_requested)
        self.fit_panel.fit_requested.connect(self.start_fit)
        self.fit_panel.cancel_requested.connect(self.cancel_fit)
        self.fit_panel.folder_changed.connect(lambda _: self._sync_fit_panel())
        self.fit_panel.preset_changed.connect(self._on_preset_changed)

    def _build_menus(self) -> None:
        file_menu = self.menuBar().addMenu("&File")
        open_action = QAction("&Open recording…", self, shortcut=QKeySequence.StandardKey.Open)
        open_action.triggered.connect(self.choose_recording)
        quit_action = QAction("&Quit", self, shortcut=QKeySequence.StandardKey.Quit)
        quit_action.triggered.connect(self.close)
        file_menu.addAction(open_action)
        file_menu.addMenu(self.source_panel.recent_menu).setText("Open &recent")
        file_menu.addSeparator()
        file_menu.addAction(quit_action)
        view_menu = self.menuBar().addMenu("&View")
        self.wireframe_action = QAction("&Wireframe", self, checkable=True)
        self.wireframe_action.toggled.connect(self.viewport.set_wireframe)
        reset_action = QAction("&Reset 3D view", self)
        reset_action.triggered.connect(self.viewport.reset_view)
        view_menu.addAction(self.wireframe_action)
        view_menu.addAction(reset_action)

    def _restore_settings(self) -> None:
        settings = self.settings
        self.record_panel.set_choices(settings.record_seconds, settings.record_fps, settings.countdown_s)
        self.source_panel.set_recent(settings.recent_files)
        self.fit_panel.set_presets(list(USER_PRESETS), settings.preset)
        geometry = settings.window_geometry
        if geometry is not None:
            self.restoreGeometry(geometry)
        else:
            self.resize(1400, 860)

    # ------------------------------------------------------------------ sources
    def start_synthetic(self) -> None:
        """Live preview of the synthetic person (looping), with its point cloud."""
        self._replace_stream(lambda: FrameStream(synthetic_factory(LIVE_SYNTHETIC_FRAMES, 30), loop=True),
                             SourceKind.SYNTHETIC, "Synthetic demo: a rendered person turning (live).")

    def start_kinect(self) -> None:
        """Live preview of the Azure Kinect."""
        self._replace_stream(lambda: FrameStream(kinect_factory(self.record_panel.selected_fps())),
                             SourceKind.KINECT, "Azure Kinect (live).")

    def choose_recording(self) -> None:
        """Ask for a ``.mkv`` with the file dialog, then open it."""
        path, _ = QFileDialog.getOpenFileName(self, "Open an Azure Kinect recording", str(self.settings.last_open_folder),
                                              "Azure Kinect recordings (*.mkv);;All files (*)")
        if path:
            self.open_recording(path)

    def open_recording(self, path: str | Path) -> None:
        """Replay a k4a ``.mkv``; problems with the file appear in the error banner."""
        path = Path(path)
        self.settings.last_open_folder = path.parent
        self._replace_stream(lambda: ReplayTask(path), SourceKind.RECORDING, f"Opening {path.name}…")

    def _replace_stream(self, make: Callable[[], FrameStream | ReplayTask], kind: SourceKind, text: str) -> None:
        """Stop the current stream, then start ``make()``'s once the old thread has ended."""
        self.banner.hide()
        self._generation += 1
        self._avatar_on_view = False
        self._set_fit_recording(None)
        self.source_kind = kind
        self.source_panel.set_current(text)
        self._set_replay(None)
        self.record_panel.set_can_record(kind.is_live and self._recorder is None)
        self._stop_stream_then(lambda: self._start_stream(make()))

    def _stop_stream_then(self, then: Callable[[], None]) -> None:
        if self._stream is not None and self._stream.is_running():
            self._after_stream_stops = then
            self._stream.cancel()
        else:
            self._stream = None
            then()

    def _start_stream(self, stream: FrameStream | ReplayTask) -> None:
        self._stream = stream
        stream.packet_ready.connect(self._on_packet_ready)
        stream.errored.connect(self._on_stream_error)
        stream.stopped.connect(self._on_stream_stopped)
        if isinstance(stream, ReplayTask):
            stream.opened.connect(self._on_recording_opened)
            stream.position.connect(self._on_replay_position)
            stream.ended.connect(self._on_replay_ended)
        stream.start()
        self.statusBar().showMessage("Starting the source…", 3000)

    def _on_stream_stopped(self) -> None:
        stopped = self.sender()
        if isinstance(stopped, Task):
            stopped.stop()  # its work is over; wait the thread's last instant out
        if stopped is not self._stream:
            return
        self._stream = None
        then, self._after_stream_stops = self._after_stream_stops, None
        if then is not None:
            then()

    def _on_stream_error(self, message: str) -> None:
        if self.sender() is self._stream:
            self.source_kind = SourceKind.NONE
            self.source_panel.set_current("No source.")
            self.record_panel.set_can_record(False)
            self._set_replay(None)
        self.show_error(message)

    # ------------------------------------------------------------------ display
    def _on_packet_ready(self) -> None:
        stream = self.sender()
        packet = stream.slot.take() if stream in (self._stream, self._recorder) else None
        if packet is None:
            return
        self.show_images(packet)
        if stream is self._stream and not self._avatar_on_view:  # not while recording: the recorder gets the CPU
            self._clouds.submit(dataclasses.replace(packet, generation=self._generation))

    def _on_cloud_ready(self) -> None:
        packet = self._clouds.slot.take()
        if packet is not None and packet.generation == self._generation and not self._avatar_on_view:
            self.show_cloud(packet)

    def show_images(self, packet: FramePacket) -> None:
        """Put one frame's colour and depth images on screen."""
        self.color_view.show_color(packet.frame.color)
        self.depth_view.show_depth(packet.frame.depth)
        self.image_rate.tick()
        self._show_rates()
        self.frame_shown.emit(packet.frame.index)

    def show_cloud(self, packet: FramePacket) -> None:
        """Put one frame's segmented person (``packet.cloud``) into the 3D viewport."""
        cloud = packet.cloud
        if cloud is None or len(cloud) == 0:
            self.statusBar().showMessage(f"No person found in frame {packet.frame.index}: "
                                         "stand 0.5-4 m in front of the camera.", 3000)
            return
        self.viewport.show_point_cloud(cloud.points, cloud.colors, cloud.normals)
        self.cloud_rate.tick()
        self._show_rates()
        self.cloud_shown.emit(packet.frame.index)

    def _show_rates(self) -> None:
        self.fps_label.setText(f"images {self.image_rate.fps:.1f} frames/s   "
                               f"3D {self.cloud_rate.fps:.1f} frames/s")

    # ------------------------------------------------------------------ replay
    def _set_replay(self, info: RecordingInfo | None) -> None:
        state = self.replay_state
        state.frame_count = 0 if info is None else info.frame_count
        state.fps = 30 if info is None else info.fps
        state.index = 0
        state.playing = False
        self.replay_bar.sync()

    def _on_recording_opened(self, info: RecordingInfo) -> None:
        self._set_replay(info)
        colour = info.color_mode or "no colour"
        self.source_panel.set_current(f"{info.path.name}: {info.frame_count} frames at {info.fps} fps, "
                                      f"{info.duration_s:.1f} s, {info.depth_mode}, {colour}.")
        self.source_panel.set_recent(self.settings.add_recent_file(info.path))
        self._set_fit_recording(info.path)
        self._stream.seek(0)
        self.recording_opened.emit(info)

    def _on_seek_requested(self, index: int) -> None:
        self._avatar_on_view = False
        if isinstance(self._stream, ReplayTask):
            self._stream.seek(index)

    def _on_play_requested(self, play: bool) -> None:
        if not isinstance(self._stream, ReplayTask):
            return
        self._avatar_on_view = False
        self._stream.play() if play else self._stream.pause()
        self.replay_state.playing = play
        self.replay_bar.sync()

    def _on_replay_position(self, index: int) -> None:
        if self.sender() is self._stream:
            self.replay_state.index = index
            self.replay_bar.sync()

    def _on_replay_ended(self) -> None:
        self.replay_state.playing = False
        self.replay_bar.sync()

    # ------------------------------------------------------------------ recording
    @property
    def recording_progress(self) -> RecordingProgress | None:
        """Figures of the recording in progress, or None when not recording."""
        return self._progress

    def start_recording(self) -> None:
        """Count down, then record the live source to a new ``.mkv`` in the recordings folder."""
        if not self.source_kind.is_live or self._recorder is not None or self._countdown is not None:
            return
        panel = self.record_panel
        self.settings.record_seconds = panel.seconds.value()
        self.settings.record_fps = panel.selected_fps()
        self.settings.countdown_s = panel.countdown.value()
        self._countdown = Countdown(panel.countdown.value())
        if self._countdown.remaining == 0:
            self._countdown = None
            self._stop_stream_then(self._start_recorder)
        else:
            panel.show_countdown(self._countdown.remaining)
            self._countdown_timer.start()

    def _on_countdown_tick(self) -> None:
        if self._countdown is None or not self._countdown.tick():
            if self._countdown is not None:
                self.record_panel.show_countdown(self._countdown.remaining)
            return
        self._countdown_timer.stop()
        self._countdown = None
        self._stop_stream_then(self._start_recorder)

    def _start_recorder(self) -> None:
        seconds, fps = self.settings.record_seconds, self.settings.record_fps
        if self.source_kind == SourceKind.KINECT:
            factory = kinect_factory(fps)
        else:
            factory = synthetic_factory(max(1, round(seconds * fps)), fps)
        path = _new_recording_path(self.settings.recordings_folder)
        self._progress = RecordingProgress(fps, seconds)
        self._recorder = RecordTask(factory, path, seconds)
        self._recorder.progress.connect(self._on_record_progress)
        self._recorder.packet_ready.connect(self._on_packet_ready)
        self._recorder.done.connect(self._on_recording_done)
        self._recorder.errored.connect(self._on_recording_error)
        self._recorder.stopped.connect(self._on_recorder_stopped)
        self.record_panel.show_recording(self._progress)
        self._recorder.start()
        self.statusBar().showMessage(f"Recording to {path}…")

    def stop_recording(self) -> None:
        """Stop the countdown (back to live preview) or end the recording, keeping its frames."""
        if self._countdown is not None:
            self._countdown_timer.stop()
            self._countdown = None
            self.record_panel.show_finished("Recording cancelled.")
        elif self._recorder is not None:
            self._recorder.cancel()

    def _on_record_progress(self, progress: tuple[int, int]) -> None:
        if self._progress is not None:
            self._progress.add(*progress)
            self.record_panel.show_recording(self._progress)

    def _on_recording_done(self, summary: RecordingSummary) -> None:
        self.record_panel.show_finished(f"Wrote {summary.path.name}: {summary.frames} frames, "
                                        f"{summary.duration_s:.2f} s, {summary.dropped} dropped.")
        self.recording_finished.emit(summary)
        if summary.frames > 0:
            self.open_recording(summary.path)

    def _on_recording_error(self, message: str) -> None:
        self.record_panel.show_finished("The recording stopped with an error; frames written so far are kept.")
        self.show_error(message)

    def _on_recorder_stopped(self) -> None:
        if self._recorder is not None:
            self._recorder.stop()
        self._recorder = None
        self._progress = None
        self.record_panel.set_can_record(self.source_kind.is_live)

    # ------------------------------------------------------------------ fit
    @property
    def fit_monitor(self) -> FitMonitor | None:
        """The progress of the current (or last) fit, or None before the first."""
        return self._fit_monitor

    def fit_is_running(self) -> bool:
        return self._fit is not None

    @property
    def fit_cancelling(self) -> bool:
        """True from Cancel until the fit worker has stopped."""
        return self._fit is not None and self._fit_cancelled

    def _set_fit_recording(self, path: Path | None) -> None:
        """The recording Fit works on (None: none open); its default folder is ``NAME_avatar/``."""
        if path != self._recording and path is not None:
            self.fit_panel.set_folder(default_avatar_folder(path))
        self._recording = path
        if self._fit is None:
            self.fit_panel.show_status("Open a recording to fit an avatar to it." if path is None
                                       else f"Ready to fit {path.name}.")
        self._sync_fit_panel()

    def _fit_folder(self) -> Path | None:
        folder = self.fit_panel.folder()
        if folder is None and self._recording is not None:
            folder = default_avatar_folder(self._recording)
        return folder

    def _sync_fit_panel(self) -> None:
        """Fit enabled on an open recording while no fit runs; Resume where a checkpoint waits."""
        folder = self._fit_folder()
        state = fit_folder_state(folder) if folder is not None else FitFolderState.NEW
        self.fit_panel.set_running(self._fit is not None, can_fit=self._recording is not None, label=state.value)

    def _on_preset_changed(self, name: str) -> None:
        self.settings.preset = name

    def start_fit(self, config: FitConfig | None = None) -> None:
        """Fit the open recording with the chosen preset (``config``, a ``core.fit.FitConfig``,
        overrides it), resuming from the folder's checkpoint unless the folder holds a finished fit."""
        folder = self._fit_folder()
        if self._recording is None or self._fit is not None or folder is None:
            return
        self.banner.hide()
        self.settings.preset = self.fit_panel.preset()
        state = fit_folder_state(folder)
        resume = state is not FitFolderState.FINISHED
        self._fit_monitor, self._fit_cancelled = None, False
        self.fit_panel.show_monitor(None)
        self._fit = FitTask(self._recording, folder, preset=self.settings.preset, config=config,
                            device=self.settings.device, resume=resume,
                            mesh_resolution=self.settings.mesh_resolution)
        self._fit.configured.connect(self._on_fit_configured)
        self._fit.progressed.connect(self._on_fit_progressed)
        self._fit.done.connect(self._on_fit_done)
        self._fit.errored.connect(self._on_fit_error)
        self._fit.stopped.connect(self._on_fit_stopped)
        self._sync_fit_panel()
        verb = "Resuming" if state is FitFolderState.RESUMABLE else "Fitting"
        self.fit_panel.show_status(f"{verb} {self._recording.name} "
                                   f"({self.settings.preset}) into {folder}…")
        self.side_tabs.setCurrentWidget(self.fit_panel)
        self._fit.start()

    def cancel_fit(self) -> None:
        """Stop the fit at its next iteration; its checkpoint lets Resume continue it."""
        if self._fit is not None:
            self._fit_cancelled = True
            self._fit.cancel()
            self._take_fit_reports()  # the panel shows where the fit stops (at most one iteration on)
            self.fit_panel.show_status("Cancelling at the next iteration…")

    def _on_fit_configured(self, config: FitConfig) -> None:
        if self.sender() is self._fit:
            self._fit_monitor = FitMonitor(pretrain_iterations=config.pretrain_iterations)

    def _on_fit_progressed(self) -> None:
        if self.sender() is self._fit:
            self._take_fit_reports()

    def _take_fit_reports(self) -> None:
        """Fold every waiting report into the monitor and redraw the panel once."""
        if self._fit is None or self._fit_monitor is None:
            return
        for progress in self._fit.mailbox.take_all():
            self._fit_monitor.add(progress)
        self.fit_panel.show_monitor(self._fit_monitor)
        self.fit_progressed.emit()

    def _on_fit_done(self, result: FitResult | None) -> None:
        self._take_fit_reports()
        if result is None:
            self.fit_panel.show_status("Fit cancelled; Resume continues from its checkpoint.")
            return
        self._fit_cancelled = False  # a Cancel that came too late (while meshing) did not stop it
        if self._fit_monitor is not None:
            self._fit_monitor.finish()
            self.fit_panel.show_monitor(self._fit_monitor)
        self.show_avatar_mesh(result.mesh)
        self.fit_panel.show_status(f"Avatar written to {result.folder}.")
        self.fit_finished.emit(result)

    def show_avatar_mesh(self, mesh) -> None:
        """Show a canonical-frame ``trimesh.Trimesh`` upright in the viewport, in place of the live cloud."""
        self._avatar_on_view = True
        self.viewport.clear()
        self.viewport.show_mesh(canonical_to_view(mesh.vertices), mesh.faces)

    def _on_fit_error(self, message: str) -> None:
        self._take_fit_reports()
        self.fit_panel.show_status("The fit stopped with an error (see above).")
        self.show_error(message)

    def _on_fit_stopped(self) -> None:
        task = self.sender()
        if isinstance(task, Task):
            task.stop()
        if task is not self._fit:
            return
        self._take_fit_reports()
        self._fit = None
        self._sync_fit_panel()
        self.fit_stopped.emit(self._fit_cancelled)

    # ------------------------------------------------------------------ errors
    def show_error(self, message: str) -> None:
        """Show a worker's or a file's problem: banner, status bar and log."""
        log.error("%s", message)
        self.banner.show_message(message)
        self.statusBar().showMessage(message, 15_000)
        self.error_shown.emit(message)

    # ------------------------------------------------------------------ drag and drop
    def dragEnterEvent(self, event: QDragEnterEvent) -> None:
        if _dropped_recording(event) is not None:
            event.acceptProposedAction()

    def dropEvent(self, event: QDropEvent) -> None:
        path = _dropped_recording(event)
        if path is not None:
            event.acceptProposedAction()
            self.open_recording(path)

    # ------------------------------------------------------------------ closing
    def closeEvent(self, event: QCloseEvent) -> None:
        """Stop every worker (a recording keeps its frames, a fit its checkpoint), release the
        viewport, save settings."""
        self._countdown_timer.stop()
        for task in (self._fit, self._recorder, self._stream, self._clouds):
            if task is not None:
                task.stop(timeout_ms=60_000)  # a fit stops at its next iteration, after a checkpoint
        self._fit = self._recorder = self._stream = None
        self._after_stream_stops = None
        self.settings.window_geometry = self.saveGeometry()
        self.viewport.close_renderer()
        super().closeEvent(event)


def _dropped_recording(event: QDragEnterEvent | QDropEvent) -> Path | None:
    """The first local ``.mkv`` among the dragged URLs, if any."""
    for url in event.mimeData().urls():
        if url.isLocalFile() and url.toLocalFile().lower().endswith(".mkv"):
            return Path(url.toLocalFile())
    return None


def _new_recording_path(folder: Path) -> Path:
    """``folder/capture-YYYYmmdd-HHMMSS.mkv``, with ``-2``, ``-3``… when that name is taken."""
    stem = time.strftime("capture-%Y%m%d-%H%M%S")
    path, n = folder / f"{stem}.mkv", 2
    while path.exists():
        path, n = folder / f"{stem}-{n}.mkv", n + 1
    return path


def run_gui(recording: str | Path | None = None, settings_path: str | Path | None = None) -> int:
    """Open the window (optionally replaying ``recording``) and run Qt's event loop."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    app = QApplication.instance() or QApplication(sys.argv[:1])
    app.setApplicationName("PINA Studio")
    app.setOrganizationName("PINA Studio")
    window = MainWindow(StudioSettings(settings_path) if settings_path else None)
    window.show()
    if recording is not None:
        window.open_recording(recording)
    return app.exec()
