"""Shared fixtures: the real Azure Kinect recording in ../shared/data/kinect/."""

from pathlib import Path

import pytest

KINECT_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kinect"


@pytest.fixture(scope="session")
def kinect_recording() -> Path:
    """Path of the real k4arecorder file (a mug on a desk); skips where shared/ is absent."""
    path = KINECT_DIR / "recording.mkv"
    if not path.exists():
        pytest.skip(f"the real Azure Kinect recording is not at {path} (shared/ absent)")
    return path
