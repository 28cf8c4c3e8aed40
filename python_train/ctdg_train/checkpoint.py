"""A run's checkpoint, written the same way by every training script."""

from __future__ import annotations

import os
from pathlib import Path

import torch


def save(path: Path, **fields) -> None:
    """torch.save of `fields` to a temporary file renamed over `path`: a run killed mid-write
    keeps its previous checkpoint."""
    tmp = path.with_suffix(".tmp")
    torch.save(fields, tmp)
    os.replace(tmp, path)
