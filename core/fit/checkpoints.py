"""The fit's checkpoints: written atomically, resumed on the same data, a damaged one set aside."""

from __future__ import annotations

import os
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from core.files import CHECKPOINT as CHECKPOINT  # re-exported: the fit's checkpoint name
from core.fit.config import FitConfig


class FitWarning(UserWarning):
    """Something the fit worked around (a damaged checkpoint set aside); one sentence."""


def _load_checkpoint(path: Path, device: torch.device) -> dict | None:
    """The checkpoint at ``path``, or None when there is none or it is damaged (then it is
    set aside with a warning, so the fit starts over instead of failing on every rerun)."""
    if not path.is_file():
        return None
    try:
        saved = torch.load(path, map_location=device, weights_only=False)
        if not isinstance(saved, dict) or not {"run", "model", "optimizer", "rng"} <= saved.keys():
            raise ValueError("some of its parts are missing")
    except Exception as error:  # torch raises many types for a damaged file
        _set_aside(path, error)
        return None
    return saved


def _set_aside(path: Path, error: Exception) -> None:
    """Rename a damaged checkpoint to ``checkpoint.damaged.pt`` and say so."""
    damaged = path.with_name(f"{path.stem}.damaged{path.suffix}")
    os.replace(path, damaged)
    reason = str(error).splitlines()[0][:120] if str(error) else type(error).__name__
    warnings.warn(f"{path} is damaged ({reason}); it was moved to {damaged.name} and the fit starts over.",
                  FitWarning, stacklevel=3)


@dataclass
class _RunState:
    stage: str = "pretrain"
    iteration: int = 0    # iterations done in the current stage
    lr_scale: float = 1.0
    retries: int = 0


def _checkpoint(model, optimizer, sampler, state: _RunState, fingerprint: str, config: FitConfig) -> dict:
    return {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "rng": sampler.state(),
            "run": asdict(state), "fingerprint": fingerprint, "config": asdict(config)}
