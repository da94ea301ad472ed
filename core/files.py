"""Writing files so that a crash never leaves a half one behind."""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import BinaryIO, Callable


def write_atomic(path: str | os.PathLike, write: Callable[[BinaryIO], object]) -> None:
    """Call ``write(file)`` on a new temporary file beside ``path``, then rename it over ``path``.

    A crash or an exception leaves ``path`` as it was (the temporary file is removed). The
    file gets the usual permissions of a new file (the umask's), which ``tempfile.mkstemp``'s
    owner-only 0600 would not give. Raises the ``OSError`` of a folder that cannot be written.
    """
    path = Path(path)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        with temporary.open("xb") as file:
            write(file)
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
