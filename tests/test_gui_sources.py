"""The source picker's new cameras: listed with their reasons, and a live RealSense (a fake of
pyrealsense2) recorded from the window to a .bag that then replays."""

from __future__ import annotations

import sys

import pytest

pytest.importorskip("pytestqt")

from conftest_gui import no_leftover_workers, studio_settings, window  # noqa: F401,E402 (fixtures)
from test_realsense import FakeRealSense, frameset  # noqa: E402

from app.models import SourceKind  # noqa: E402

SIGNAL_TIMEOUT_MS = 60_000


def test_the_picker_lists_femto_and_realsense_greyed_out_with_their_reasons(window):
    from capture.orbbec import orbbec_status
    from capture.realsense import realsense_status

    buttons = window.source_panel.camera_buttons
    assert set(buttons) == {"orbbec", "realsense"}
    for name, status in (("orbbec", orbbec_status()), ("realsense", realsense_status())):
        assert not status[0]  # no camera on the test machines
        assert not buttons[name].isEnabled() and buttons[name].toolTip() == status[1]
    assert window.source_panel.folder_button.isEnabled()


class EndlessFrames:
    """A camera that keeps delivering: framesets 200 ms apart (5 fps)."""

    def __init__(self) -> None:
        self.count = 0

    def __bool__(self) -> bool:
        return True

    def pop(self, _index: int):
        item = frameset(0)
        for frame in (item.depth, item.color):
            frame.timestamp_ms = 1000.0 + 200.0 * self.count
        self.count += 1
        return item


def test_a_live_realsense_records_to_a_bag_that_replays(qtbot, studio_settings, monkeypatch):
    import app.main_window as main_window

    fake = FakeRealSense([])
    fake.script = EndlessFrames()
    monkeypatch.setitem(sys.modules, "pyrealsense2", fake.module)
    monkeypatch.setattr(main_window, "camera_statuses", lambda: [
        ("orbbec", "Orbbec Femto (live)", False, "no Femto"),
        ("realsense", "Intel RealSense (live)", True, "Intel RealSense D435 is connected.")])
    win = main_window.MainWindow(studio_settings)
    qtbot.addWidget(win)
    win.show()
    try:
        win.record_panel.set_choices(seconds=1.0, fps=5, countdown_s=0)
        with qtbot.waitSignal(win.frame_shown, timeout=SIGNAL_TIMEOUT_MS):
            win.source_panel.camera_buttons["realsense"].click()
        assert win.source_kind is SourceKind.REALSENSE and win.record_panel.record_button.isEnabled()
        opened = qtbot.waitSignal(win.recording_opened, timeout=SIGNAL_TIMEOUT_MS)
        with qtbot.waitSignal(win.recording_finished, timeout=SIGNAL_TIMEOUT_MS) as finished:
            win.record_panel.record_button.click()
        summary = finished.args[0]
        assert summary.path.suffix == ".bag" and summary.frames == 5
        opened.wait()
        assert opened.args[0].frame_count == 5 and opened.args[0].depth_mode == "848x480"
    finally:
        win.close()
