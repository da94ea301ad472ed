"""Fixtures of the GUI tests (imported by tests/test_gui.py; not a pytest conftest).

The window tests run in-process on Qt's ``offscreen`` platform (set before the
QApplication exists), where Open3D's viewport still renders for real through Mesa's EGL.
:func:`xvfb_display` starts an ``Xvfb`` server for the test that runs the window on the
``xcb`` platform (real X11 + OpenGL) in a subprocess.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")

RECORDING_FRAMES = 6
RECORDING_FPS = 5


@pytest.fixture(autouse=True)
def no_leftover_workers() -> Iterator[None]:
    """Fail a test that leaves a worker thread running (windows stop theirs when closed)."""
    from app.workers import running_tasks

    yield
    leftover = running_tasks()
    for task in leftover:
        task.stop()
    assert not leftover, f"worker threads still running after the test: {leftover}"


@pytest.fixture
def studio_settings(tmp_path: Path):
    """Settings in a temporary INI file; recordings go to ``tmp_path/recordings``."""
    from app.settings import StudioSettings

    settings = StudioSettings(tmp_path / "settings.ini")
    settings.recordings_folder = tmp_path / "recordings"
    settings.countdown_s = 0
    return settings


@pytest.fixture
def window(qtbot, studio_settings):
    """The real main window, shown; closed (workers stopped) at the end of the test."""
    from app.main_window import MainWindow

    main = MainWindow(studio_settings)
    qtbot.addWidget(main)
    main.show()
    yield main
    main.close()


@pytest.fixture(scope="session")
def synthetic_recording(tmp_path_factory) -> Path:
    """A short k4a recording of the synthetic person (6 frames at 5 fps, NFOV + 720p)."""
    from capture.recording import record
    from capture.synthetic import SyntheticSource

    path = tmp_path_factory.mktemp("gui") / "synthetic.mkv"
    with SyntheticSource(num_frames=RECORDING_FRAMES, fps=RECORDING_FPS, seed=1) as source:
        record(source, path)
    return path


@pytest.fixture(scope="session")
def xvfb_display() -> Iterator[str]:
    """An X display for the xcb test: ``$DISPLAY`` if set, else a fresh ``Xvfb`` server
    (Debian package ``xvfb``; the test is skipped, saying so, where it is not installed)."""
    if os.environ.get("DISPLAY"):
        yield os.environ["DISPLAY"]
        return
    if shutil.which("Xvfb") is None:
        pytest.skip("Xvfb is not installed (Debian: apt-get install xvfb and Qt's xcb libraries)")
    read_fd, write_fd = os.pipe()
    server = subprocess.Popen(["Xvfb", "-displayfd", str(write_fd), "-screen", "0", "1280x800x24", "-nolisten", "tcp"],
                              pass_fds=(write_fd,), stderr=subprocess.DEVNULL)
    os.close(write_fd)
    with os.fdopen(read_fd) as pipe:
        display = f":{pipe.readline().strip()}"
    try:
        yield display
    finally:
        server.terminate()
        server.wait()
