"""Checks of every command's arguments, run by argparse before any work starts.

Each factory returns an argparse ``type=`` callable that turns the text into its value or
raises ``argparse.ArgumentTypeError`` with the end of a sentence; :class:`Parser` prints
that as one line and exits with code 2. A new subcommand gets the checks by naming them
in its ``add_argument`` calls:

* inputs: :func:`recording` (a .mkv, a .bag or an RGB-D folder), :func:`input_file` (a ground truth .mkv),
  :func:`input_path` (an
  avatar folder or its ``avatar.pt``, a ground-truth folder), :func:`motion` (a shipped
  motion's name, or a .bvh/.npz file);
* outputs: :func:`output_file` (allowed suffixes, a writable folder), :func:`output_folder`
  (a folder that may not exist yet, under a writable one);
* numbers: :func:`integer` (a closed range), :func:`positive_float` (:data:`seconds`,
  :data:`frame_rate`), :func:`non_negative_float`, :func:`resolution`.

Nothing here imports torch, so a bad argument is answered at once.
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn, cast

from capture.source import is_rgbd_folder
from core.files import folder_problem, write_problem

Check = Callable[[str], object]

MIN_RESOLUTION, MAX_RESOLUTION = 16, 1024  # grid cells per axis: below 16 nothing is left, above 1024 it never ends
_ZIP_MAGIC = b"PK\x03\x04"
_MOTION_SUFFIXES = (".bvh", ".npz", ".glb", ".gltf")


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (``pina-studio fit: error: ...``) and
    exit code 2, like every other user error; ``--help`` still shows the usage."""

    def error(self, message: str) -> NoReturn:
        message = message.rstrip(".")
        self.exit(2, f"{self.prog}: error: {message}.\n")


def _named(name: str, check: Check) -> Check:
    """``check`` with ``__name__`` set, which argparse prints for an unexpected ValueError."""
    check.__name__ = name
    return check


def _plain(path: Path) -> Path:
    """``~`` expanded: a shell that did not expand it leaves the literal character."""
    return path.expanduser()


def input_file(what: str = "file") -> Check:
    """An existing, readable file (not a folder); ``what`` names it in the error."""
    def check(text: str) -> Path:
        path = _plain(Path(text))
        if not path.exists():
            raise argparse.ArgumentTypeError(f"the {what} {path} does not exist")
        if path.is_dir():
            raise argparse.ArgumentTypeError(f"{path} is a folder; give the {what} file inside it")
        if not os.access(path, os.R_OK):
            raise argparse.ArgumentTypeError(f"the {what} {path} cannot be read (permission denied)")
        return path
    return _named(what, check)


def recording(text: str) -> Path:
    """An existing recording: a readable file (``.mkv``, ``.bag``) or an RGB-D image folder
    (what it holds is checked when it is opened)."""
    path = _plain(Path(text))
    if not path.exists():
        raise argparse.ArgumentTypeError(f"the recording {path} does not exist")
    if not os.access(path, os.R_OK):
        raise argparse.ArgumentTypeError(f"the recording {path} cannot be read (permission denied)")
    if path.is_dir() and not is_rgbd_folder(path):
        raise argparse.ArgumentTypeError(f"{path} is a folder but not an RGB-D sequence (no depth.txt, depth/ or "
                                         "pina_rgbd.json); give a .mkv, a .bag or an RGB-D folder (docs/sensors.md)")
    return path


recording.__name__ = "recording"


def input_path(what: str) -> Check:
    """An existing file or folder (an avatar, a ground truth)."""
    def check(text: str) -> Path:
        path = _plain(Path(text))
        if not path.exists():
            raise argparse.ArgumentTypeError(f"the {what} {path} does not exist")
        return path
    return _named(what, check)


def output_file(*suffixes: str) -> Check:
    """A file path with one of ``suffixes`` (case-insensitive) in an existing, writable folder."""
    def check(text: str) -> Path:
        path = _plain(Path(text))
        suffix = path.suffix.lower()
        if suffix not in suffixes:
            written = ", ".join(suffixes[:-1]) + f" or {suffixes[-1]}" if len(suffixes) > 1 else suffixes[0]
            raise argparse.ArgumentTypeError(f"{path}: this command writes {written}, "
                                             f"not {suffix or 'a file without suffix'}")
        problem = write_problem(path)
        if problem is not None:
            raise argparse.ArgumentTypeError(problem)
        return path
    return _named("output file", check)


def output_folder(text: str) -> Path:
    """A folder that exists or can be made: not a file, under a writable existing folder."""
    path = _plain(Path(text))
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{path} is a file; give a folder to write into")
    existing = path if path.exists() else next((p for p in path.absolute().parents if p.exists()), Path("/"))
    if not existing.is_dir():
        raise argparse.ArgumentTypeError(f"cannot make {path}: {existing} is a file, not a folder")
    problem = folder_problem(existing)
    if problem is not None:
        raise argparse.ArgumentTypeError(f"cannot write into {path}: {problem}")
    return path


def motion(text: str) -> str:
    """A shipped motion's name (checked when loaded), or an existing .bvh/.npz/.glb/.gltf file; a
    ``.npz`` must be numpy's zip of arrays (a pickle is never loaded)."""
    path = _plain(Path(text))
    if path.suffix.lower() not in _MOTION_SUFFIXES and os.sep not in text:
        return text
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"the motion file {path} does not exist" if not path.exists()
                                         else f"the motion {path} is a folder, not a motion file")
    if path.suffix.lower() == ".npz":
        with open(path, "rb") as stream:
            if stream.read(4) != _ZIP_MAGIC:
                raise argparse.ArgumentTypeError(f"{path} is not a .npz file (numpy's zip of arrays)")
    return str(path)


def integer(low: int, high: int | None = None) -> Check:
    """A whole number in ``[low, high]`` (no upper bound when ``high`` is None)."""
    def check(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if value < low or (high is not None and value > high):
            bounds = f"at least {low}" if high is None else f"between {low} and {high}"
            raise argparse.ArgumentTypeError(f"must be {bounds}, not {value}")
        return value
    return _named("integer", check)


def resolution(text: str) -> int:
    """Grid cells per axis of a mesh, in [MIN_RESOLUTION, MAX_RESOLUTION]."""
    return cast(int, integer(MIN_RESOLUTION, MAX_RESOLUTION)(text))


def _number(text: str) -> float:
    """``text`` as a float, or the argparse error saying it is not a number."""
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None


def positive_float(largest: float) -> Check:
    """A number above zero and at most ``largest`` (seconds, frames per second): beyond it
    the work would not end or not fit in memory."""
    def check(text: str) -> float:
        value = _number(text)
        if not (math.isfinite(value) and 0 < value <= largest):
            raise argparse.ArgumentTypeError(f"must be above 0 and at most {largest:g}, not {text}")
        return value
    return _named("number", check)


def non_negative_float(largest: float) -> Check:
    """A number from 0 to ``largest`` (a share of a GPU per task: 0 none, 0.5 two tasks on one)."""
    def check(text: str) -> float:
        value = _number(text)
        if not (math.isfinite(value) and 0 <= value <= largest):
            raise argparse.ArgumentTypeError(f"must be between 0 and {largest:g}, not {text}")
        return value
    return _named("number", check)


seconds = positive_float(3600.0)  # a recording's length: at most an hour
frame_rate = positive_float(240.0)  # frames per second of a resampled motion
