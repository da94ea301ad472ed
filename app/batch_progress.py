"""What a person watching ``pina-studio batch`` sees: one line per recording and an overall bar.

Each recording's line is its stage, iteration and ETA while its task runs (read from the task's
``DIR/<stem>/status.json``), then ``done in ...`` or ``failed: <reason>``. On a terminal the
block is redrawn in place once a second; into a file or a pipe a line is printed only when a
recording changes stage or ends, so a log stays readable.
"""

from __future__ import annotations

import json
import math
import sys
import time
from typing import TextIO

from app.batch_plan import STATUS_FILE, BatchJob, RecordingResult

BAR_WIDTH = 24


def read_status(job: BatchJob, run_id: str) -> dict | None:
    """The running task's last status of this batch run, or None (not started, or another run's)."""
    try:
        status = json.loads((job.folder / STATUS_FILE).read_text())
    except (OSError, ValueError):
        return None
    return status if status.get("run_id") == run_id else None


def duration(seconds: float | None) -> str:
    """``1:02:03``, ``2:03`` or ``?``: a time for a progress line."""
    if seconds is None or math.isnan(seconds) or seconds < 0:
        return "?"
    minutes, secs = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


def recording_line(result: RecordingResult | None, status: dict | None) -> str:
    """A recording's state in a few words: queued, its stage now, or how it ended."""
    if result is not None and result.status == "done":
        total = sum(stage.get("seconds") or 0.0 for stage in result.stages.values())
        return f"done in {duration(total)}" if result.ran else "done (already)"
    if result is not None and result.status == "failed":
        return f"failed: {result.reason}"
    if status is None:
        return "queued"
    line = f"{status['stage']:<10}"
    if status.get("total"):
        line += f" {status['iteration']}/{status['total']}  ETA {duration(status.get('eta_s'))}"
    if status.get("attempt", 1) > 1:
        line += f"  (attempt {status['attempt']})"
    return line


class BatchView:
    """Draws the batch's progress on ``stream`` (stderr by default); ``quiet``: only the end."""

    def __init__(self, jobs: list[BatchJob], *, stream: TextIO | None = None, quiet: bool = False) -> None:
        self.jobs, self.stream, self.quiet = jobs, stream or sys.stderr, quiet
        self.live = bool(getattr(self.stream, "isatty", lambda: False)()) and not quiet
        self.started = time.perf_counter()
        self.width = max((len(job.name) for job in jobs), default=0)
        self.drawn = 0  # lines of the block on screen (terminal)
        self.printed: dict[str, str] = {}  # per recording, the state last printed (log)

    def show(self, results: dict[str, RecordingResult], statuses: dict[str, dict | None]) -> None:
        """Redraw (terminal) or print what changed (log) for ``results`` (finished) and ``statuses`` (running)."""
        if self.quiet:
            return
        lines = {job.name: recording_line(results.get(job.name), statuses.get(job.name)) for job in self.jobs}
        overall = self.overall(results)
        if self.live:
            self._redraw([f"  {name:<{self.width}}  {line}" for name, line in lines.items()] + [overall])
            return
        for name, line in lines.items():
            state = line.split()[0] if line else ""
            if self.printed.get(name) != state:
                self.printed[name] = state
                print(f"  {name:<{self.width}}  {line}", file=self.stream, flush=True)
                if line.startswith(("done", "failed")):
                    print(overall, file=self.stream, flush=True)

    def overall(self, results: dict[str, RecordingResult]) -> str:
        """``[######------] 2/4 finished (1 failed)  elapsed 3:10  ETA 3:10``."""
        total = len(self.jobs)
        finished = [r for r in results.values() if r.status in ("done", "failed")]
        failed = sum(r.status == "failed" for r in finished)
        worked = sum(bool(r.ran) or r.status == "failed" for r in finished)
        elapsed = time.perf_counter() - self.started
        filled = round(BAR_WIDTH * len(finished) / max(1, total))
        eta = elapsed / worked * (total - len(finished)) if worked else None
        return (f"[{'#' * filled}{'-' * (BAR_WIDTH - filled)}] {len(finished)}/{total} finished"
                + (f" ({failed} failed)" if failed else "") + f"  elapsed {duration(elapsed)}"
                + (f"  ETA {duration(eta)}" if len(finished) < total else ""))

    def _redraw(self, lines: list[str]) -> None:
        up = f"\x1b[{self.drawn}F" if self.drawn else ""
        self.stream.write(up + "".join(f"\x1b[2K{line}\n" for line in lines))
        self.stream.flush()
        self.drawn = len(lines)
