"""Writing files so that a crash never leaves a half one behind; the names of an avatar folder's files."""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

# An avatar folder's files, named here (no torch) so that the window reads the folder without loading the fit
CHECKPOINT = "checkpoint.pt"  # the fit's checkpoint (core.fit.checkpoints)
CANONICAL_MESH = "canonical.ply"  # the finished fit's canonical mesh (core.pipeline)
DRAFT_FOLDER = "draft"  # the draft fit's checkpoint, in the avatar folder until the poses are refined
REFINED_POSES = "refined_poses.npz"  # the training frames' refined poses, so that a resumed fit skips the draft


def write_atomic(path: str | os.PathLike, write: Callable[[BinaryIO], object]) -> None:
    """Call ``write(file)`` on a new temporary file beside ``path``, then rename it over ``path``.

    A crash or an exception leaves ``path`` as it was (the temporary file is removed). The
    file gets the usual permissions of a new file (the umask's), which ``tempfile.mkstemp``'s
    owner-only 0600 would not give. Raises the ``OSError`` of a folder that cannot be written.
    """
    def write_file(temporary: Path) -> None:
        with temporary.open("xb") as file:
            write(file)

    replace_atomic(path, write_file)


def replace_atomic(path: str | os.PathLike, write_to: Callable[[Path], object]) -> None:
    """Call ``write_to(temporary)`` for a writer that wants a path (open3d, a library that picks
    the format by suffix: the temporary name ends with ``path``'s suffix), then rename the
    temporary file over ``path``; as :func:`write_atomic`, nothing is left half written."""
    path = Path(path)
    temporary = path.with_name(f".{path.stem}.{os.getpid()}.{secrets.token_hex(4)}.tmp{path.suffix}")
    try:
        write_to(temporary)
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def write_problem(path: str | os.PathLike) -> str | None:
    """Why ``path`` cannot be written as a file, as a sentence without its full stop
    (``"cannot write /x/y.glb: the folder /x does not exist"``), or None when it can."""
    path = Path(path)
    if path.is_dir():
        return f"{path} is a folder; give a file name to write"
    problem = folder_problem(path.parent)
    return None if problem is None else f"cannot write {path}: {problem}"


def folder_problem(folder: str | os.PathLike) -> str | None:
    """Why no file can be written in ``folder`` (``"the folder /x is not writable"``), or None.

    The folder is probed by creating (and removing) a hidden file in it, which also
    catches read-only file systems and root's folders that ``os.access`` calls writable.
    """
    folder = Path(folder)
    if not folder.exists():
        return f"the folder {folder} does not exist"
    if not folder.is_dir():
        return f"{folder} is a file, not a folder"
    probe = folder / f".pina-studio.{os.getpid()}.{secrets.token_hex(4)}.probe"
    try:
        probe.open("xb").close()
    except OSError:
        return f"the folder {folder} is not writable"
    probe.unlink(missing_ok=True)
    return None


def save_atomic(obj: object, path: Path) -> None:
    """torch.save to a temporary file beside ``path``, then rename: never a half file."""
    import torch  # here, so that writing other files never loads it

    write_atomic(path, lambda file: torch.save(obj, file))
