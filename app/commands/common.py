"""What the ``pina-studio`` subcommands share: the usage error, Ctrl-C handling, progress bars,
loading an avatar."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any


class UsageError(Exception):
    """An option the command cannot use as given (a frame out of range, an --out folder in
    use); the message says what to pass instead."""


class StopOnSignals:
    """While active, SIGINT (Ctrl-C) and SIGTERM ask the work to stop (``stop()`` turns
    True) instead of killing it, so a fit writes its checkpoint at the next iteration; a
    second signal stops at once (KeyboardInterrupt). ``exit_code`` is the shell's for the
    signal: 130 for SIGINT, 143 for SIGTERM. Outside the main thread it does nothing."""

    SIGNALS = ("SIGINT", "SIGTERM")

    def __init__(self) -> None:
        self.signal: int | None = None
        self._previous: dict[int, Any] = {}

    def __call__(self) -> bool:
        return self.signal is not None

    @property
    def exit_code(self) -> int:
        return 128 + (self.signal or 2)

    def _handle(self, signum: int, frame: object) -> None:
        if self.signal is not None:
            raise KeyboardInterrupt
        self.signal = signum

    def __enter__(self) -> StopOnSignals:
        import signal
        import threading

        if threading.current_thread() is threading.main_thread():
            for name in self.SIGNALS:
                number = getattr(signal, name)
                self._previous[number] = signal.signal(number, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        import signal

        for number, handler in self._previous.items():
            signal.signal(number, handler)
        self._previous.clear()


def load_avatar(folder: Path, device: str) -> Any:
    """The :class:`core.avatar.avatar.Avatar` in ``folder`` with the body model it skins with."""
    from core.avatar.avatar import Avatar
    from core.body.body import BodyModel

    return Avatar.load(folder, BodyModel.load(device), device)


class FitBar:
    """A tqdm bar per fit stage, fed by :class:`core.fit.loop.FitProgress` reports."""

    LABELS = {"preprocess": "preprocessing", "poses": "fitting poses (2 passes)", "draft": "fitting a draft avatar",
              "refine": "refining poses on the draft", "pretrain": "pretraining", "fit": "fitting avatar",
              "polish": "polishing the poses", "mesh": "meshing", "texture": "colouring (texture)"}

    def __init__(self, quiet: bool) -> None:
        self.quiet, self.stage = quiet, None
        self.bar: Any = None

    def __call__(self, progress: Any) -> None:
        from tqdm import tqdm

        if progress.message:
            tqdm.write(f"pina-studio: {progress.message}", file=sys.stderr)
        if self.quiet or progress.stage == "done":
            return self.close()
        if progress.stage != self.stage:
            self.close()
            self.stage = progress.stage
            self.bar = tqdm(total=progress.total, desc=self.LABELS.get(progress.stage, progress.stage), unit="it")
        self.bar.total = progress.total
        self.bar.n = progress.iteration
        if progress.losses:
            self.bar.set_postfix({name: f"{value:.3g}" for name, value in progress.losses.items()}, refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def texture_progress(done: int, total: int) -> Any:
    """A texture bake's progress as a fit report, for :class:`FitBar`."""
    from core.fit.loop import FitProgress

    return FitProgress("texture", done, total, {}, 0.0, float("nan"))


def count_progress(bar: Any) -> Callable[[int, int], None]:
    """A ``progress(done, total)`` callback (frames) that moves the tqdm ``bar``."""
    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()
    return progress


class FractionBar:
    """A tqdm bar fed by ``progress(fraction, stage text)`` callbacks."""

    def __init__(self, quiet: bool) -> None:
        from tqdm import tqdm

        self.bar = tqdm(total=100, unit="%", disable=quiet, bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}")

    def __call__(self, fraction: float, text: str) -> None:
        self.bar.set_description_str(text, refresh=False)
        self.bar.n = round(100 * fraction)
        self.bar.refresh()

    def __enter__(self) -> FractionBar:
        return self

    def __exit__(self, *exc) -> None:
        self.bar.close()
