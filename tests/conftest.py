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


def save_plain_avatar(folder: Path, translation: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Path:
    """Save a tiny avatar from before textures (no texture.png, untrained networks) of two frames
    in the rest pose, its root at ``translation`` (m, depth camera frame) in both."""
    import types

    import numpy as np
    import torch

    from core.avatar.avatar import Avatar
    from core.body.body import BodyModel
    from core.fit.config import PRESETS
    from core.fit.data import FitData
    from core.fit.loop import build_model
    from core.model.pina import canonical_body

    body_model = BodyModel.load()
    data = FitData(types.SimpleNamespace(frame_indices=np.arange(2)), np.arange(2), torch.zeros(2, 24, 3),
                   torch.tensor([translation] * 2, dtype=torch.float32),
                   canonical_body(body_model, body_model.default_phenotype()))
    torch.manual_seed(0)
    Avatar.save(build_model(data, PRESETS["tiny"], body_model), data, PRESETS["tiny"], folder)
    return folder


@pytest.fixture(scope="module")
def plain_avatar(tmp_path_factory) -> Path:
    """A saved tiny avatar from before textures (no texture.png), untrained networks."""
    return save_plain_avatar(tmp_path_factory.mktemp("plain_avatar"))
