"""Result files: each benchmark run writes its figures as JSON under ``bench/results/``.

A result file is ``bench/results/<bench>-<tag>.json`` holding one run::

    {"bench": "pose_bench", "tag": "skirt-routine-30", "source": "measured",
     "commit": "6f948fb", "dirty": false, "machine": "Linux x86_64, 2 CPUs, torch 2.13 cpu",
     "command": "bench/pose_bench.py --frames 30", "date": "2026-12-25T10:05:00Z",
     "figures": {...}}

``figures`` is the bench's own: a dict, or a list of dicts (one a fit, for ``fit_bench``).
``source`` is ``"measured"`` for a file a bench wrote, or ``"transcribed from README"`` for the
figures copied from the README of an earlier commit, whose ``commit`` is the one they were
measured at. ``bench/results_table.py`` makes the README's table from these files
(``docs/benchmarks.md``).
"""

from __future__ import annotations

import json
import os
import platform
import re
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
"""Where the result files live (committed with the code they were measured on)."""


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=RESULTS.parent, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def machine() -> str:
    """The machine in a few words: OS, CPU count, torch and its device (no host name)."""
    words = [f"{platform.system()} {platform.machine()}", f"{os.cpu_count()} CPUs"]
    try:
        import torch

        words.append(f"torch {torch.__version__}")
        if torch.cuda.is_available():
            words.append(torch.cuda.get_device_name(0))
    except ImportError:
        pass
    return ", ".join(words)


def safe_tag(tag: str) -> str:
    """``tag`` as a file-name part: letters, digits, ``.``, ``_``, ``=`` and ``-`` kept, the rest ``-``."""
    return re.sub(r"[^A-Za-z0-9._=-]+", "-", tag).strip("-") or "run"


def write_result(bench: str, tag: str, figures: dict | list, folder: Path | None = None) -> Path:
    """Write one run's ``figures`` as ``<folder>/<bench>-<tag>.json`` (default folder
    :data:`RESULTS`) with the commit, machine, command and date; returns the path."""
    folder = RESULTS if folder is None else Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    script = Path(sys.argv[0])
    try:
        script = script.resolve().relative_to(RESULTS.parent.parent)
    except ValueError:
        pass
    record = {
        "bench": bench,
        "tag": safe_tag(tag),
        "source": "measured",
        "commit": _git("rev-parse", "--short", "HEAD"),
        "dirty": bool(_git("status", "--porcelain", "--untracked-files=no")),
        "machine": machine(),
        "command": " ".join([script.as_posix(), *sys.argv[1:]]),
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "figures": figures,
    }
    path = folder / f"{bench}-{safe_tag(tag)}.json"
    path.write_text(json.dumps(record, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
    print(f"figures written to {path}")
    return path


def read_result(path: Path) -> dict:
    """One result file, checked for the fields every file carries."""
    record = json.loads(Path(path).read_text(encoding="utf-8"))
    missing = {"bench", "tag", "source", "commit", "machine", "command", "date", "figures"} - set(record)
    if missing:
        raise ValueError(f"{path}: not a result file, it lacks {', '.join(sorted(missing))}")
    return record


def add_arguments(parser) -> None:
    """The ``--tag`` and ``--no-results`` options every bench that writes result files takes."""
    parser.add_argument("--tag", default=None,
                        help="the result file's tag: bench/results/<bench>-<tag>.json (default: from the options)")
    parser.add_argument("--no-results", action="store_true", help="print the figures only, write no result file")
