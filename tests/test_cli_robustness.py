"""The avatar commands on real bad inputs: one sentence, exit code 2, nothing written half.

``texture`` with a recording that is not the avatar's (shorter than its training frames, cut
short, in view of none of its frames), ``export``/``mesh``/``animate`` of an avatar whose texture
was deleted, ``mesh --frame`` out of range; ``texture`` takes an RGB-D image folder like every other command.
"""

import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import save_plain_avatar

from app.cli import main


def files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def one_sentence(capsys) -> str:
    """The command's stderr, checked to be one line without a traceback."""
    error = capsys.readouterr().err
    assert "Traceback" not in error and error.count("\n") == 1, error
    return error


@pytest.fixture(scope="module")
def short_recording(tmp_path_factory) -> Path:
    """A one-frame recording with colour: shorter than the avatar's two training frames."""
    from capture.recording import record
    from capture.subjects import BodySubject
    from capture.synthetic import SyntheticSource

    path = tmp_path_factory.mktemp("short") / "short.mkv"
    with SyntheticSource(BodySubject("turn", num_frames=1), num_frames=1) as source:
        record(source, path)
    return path


def test_a_recording_shorter_than_the_avatars_frames_is_refused_before_baking(plain_avatar, short_recording,
                                                                              capsys):
    before = files(plain_avatar)
    assert main(["texture", str(plain_avatar), str(short_recording), "--size", "512", "--quiet"]) == 2
    error = one_sentence(capsys)
    assert "has 1 frame, but the avatar" in error and "give the recording it was fitted on" in error
    assert files(plain_avatar) == before


def test_a_truncated_recording_is_one_sentence(plain_avatar, short_recording, tmp_path, capsys):
    cut = tmp_path / "cut.mkv"
    cut.write_bytes(short_recording.read_bytes()[:200])
    before = files(plain_avatar)
    assert main(["texture", str(plain_avatar), str(cut), "--size", "512", "--quiet"]) == 2
    assert "is truncated" in one_sentence(capsys)
    assert files(plain_avatar) == before


@pytest.fixture
def textureless(plain_avatar, tmp_path) -> Path:
    """A coloured avatar whose texture.png was deleted (its appearance.npz is left)."""
    from app.commands.common import load_avatar
    from core.export.appearance import TexturedMesh, save_appearance

    folder = tmp_path / "avatar"
    shutil.copytree(plain_avatar, folder)
    shape = load_avatar(folder, "cpu").canonical_mesh(24)
    vertices, faces = np.asarray(shape.vertices, np.float32), np.asarray(shape.faces, np.int64)
    uv = np.full((len(vertices), 2), 0.5, np.float32)
    save_appearance(folder, TexturedMesh(vertices, faces, np.arange(len(vertices)), uv, faces,
                                         np.zeros((16, 16, 3), np.uint8)))
    (folder / "texture.png").unlink()
    return folder


@pytest.mark.parametrize("command", [["export", "--out", "a.glb"], ["export", "--out", "a.obj"],
                                     ["mesh", "--out", "a.ply"], ["mesh", "--frame", "0", "--out", "a.ply"],
                                     ["animate", "--motion", "turn", "--mode", "fast", "--out", "frames"]])
def test_a_deleted_texture_is_said_not_exported_grey(textureless, tmp_path, capsys, command):
    name, *options = command
    options[-1] = str(tmp_path / options[-1])
    assert main([name, str(textureless), *options, "--resolution", "24"]) == 2
    error = one_sentence(capsys)
    assert "texture.png is missing" in error and f"pina-studio texture {textureless}" in error
    assert not Path(options[-1]).exists(), "nothing written"


def test_grey_still_exports_an_avatar_whose_texture_was_deleted(textureless, tmp_path):
    assert main(["export", str(textureless), "--grey", "--resolution", "24", "--out", str(tmp_path / "a.glb"),
                 "--quiet"]) == 0
    assert (tmp_path / "a.glb").stat().st_size > 0


def test_a_frame_out_of_range_names_the_range(plain_avatar, tmp_path, capsys):
    assert main(["mesh", str(plain_avatar), "--frame", "2", "--out", str(tmp_path / "f.ply")]) == 2
    assert "fitted on 2 frames; --frame must be between 0 and 1" in one_sentence(capsys)
    assert not (tmp_path / "f.ply").exists()


def test_texture_takes_an_rgbd_folder_and_says_when_no_frame_sees_the_avatar(tmp_path, capsys):
    """A folder passes the argument check (it used to be refused as 'a folder'); an avatar 5 m
    behind the camera is in view of none of its frames: a sentence, not a traceback."""
    from capture.recording import record
    from capture.rgbd_folder import write_own_folder
    from capture.source import open_recording
    from capture.subjects import BodySubject
    from capture.synthetic import SyntheticSource

    with SyntheticSource(BodySubject("turn", num_frames=2), num_frames=2) as source:
        record(source, tmp_path / "two.mkv")
    with open_recording(tmp_path / "two.mkv") as recording:
        folder = write_own_folder(tmp_path / "seq", recording.calibration, list(recording))
    behind = save_plain_avatar(tmp_path / "behind", translation=(0.0, 0.0, -5.0))
    before = files(behind)
    assert main(["texture", str(behind), str(folder), "--size", "512", "--frames", "1", "--quiet"]) == 2
    assert "No colour frame sees the avatar" in one_sentence(capsys)
    assert files(behind) == before
