"""Run files, written atomically: every output (checkpoint, model, golden file, log summary)
goes to a hidden temporary name beside its destination, made durable, and is renamed over it,
so a run killed mid-write (or a machine losing power after it) keeps the previous file and
never leaves half a new one. Also the checkpoint
layout every training script shares: the model's weights and config, the run's flags, and
whatever else the script adds, and the rule that keeps the best validation pass; and a run's
CSV log read back as columns, for its figures and its returns."""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
import pickle
from pathlib import Path

import torch

from .cli import Failed
from .dataset import open_partial, sync_folder


def write_atomically(path: str | os.PathLike, data: bytes | str) -> None:
    """Writes `data` to `path` as a dataset is written (dataset.DatasetWriter): under a temporary
    name of this writer's own, locked until it is renamed or removed, so that two writers of one
    path never share it and the next one removes what a killed one left."""
    path = Path(path)
    tmp, f = open_partial(path)
    with f:
        try:
            f.write(data.encode() if isinstance(data, str) else data)
            f.flush()
            os.fsync(f.fileno())
            os.replace(tmp, path)  # still locked, so no sweep removes it first
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    sync_folder(path.parent)


def read_log(path: str | os.PathLike) -> dict[str, list[float]]:
    """A CSV log as one list of floats per column; a log with a header and no rows yet gives
    its columns empty, an empty file no columns. A row cut short or holding other than numbers
    is refused, naming its line."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        columns, rows = reader.fieldnames or [], list(reader)  # the header is read on first use
    log: dict[str, list[float]] = {k: [] for k in columns}
    for line, row in enumerate(rows, start=2):
        try:
            for k in columns:
                log[k].append(float(row[k]))
        except (TypeError, ValueError):  # a missing value is None
            raise ValueError(f"{path}, line {line}: not a row of {len(columns)} numbers (a log cut short?)") from None
    return log


def save(path: Path, model: torch.nn.Module, args, **fields) -> None:
    """A run's checkpoint: `model`'s weights and `config`, the `args` dataclass, and `fields`."""
    buffer = io.BytesIO()
    torch.save({"model": model.state_dict(), "config": model.config, "args": dataclasses.asdict(args), **fields},
               buffer)
    write_atomically(path, buffer.getvalue())


def improves(error: float, best: dict | None, key: str) -> bool:
    """Whether a validation pass's `error` beats the best pass so far (`best[key]`, None before
    the first): a non-finite error, a diverged run's, never does, so it is never kept."""
    return math.isfinite(error) and (best is None or error < best[key])


def chosen(best: dict | None) -> dict:
    """The best validation pass, refusing a run that had none with a finite error."""
    if best is None:
        raise Failed("no validation pass had a finite error: training diverged (try a lower learning rate); "
                           "no checkpoint was written")
    return best


def load(path: str | os.PathLike) -> dict:
    """A checkpoint's contents, or a ValueError naming the file that is not one."""
    try:
        ckpt = torch.load(path, weights_only=True, map_location="cpu")
    except (pickle.UnpicklingError, RuntimeError, EOFError) as e:
        # torch.load's UnpicklingError is a file of another kind, its RuntimeError a damaged archive.
        raise ValueError(f"{path}: not a torch checkpoint ({type(e).__name__})") from e
    if not isinstance(ckpt, dict) or not {"model", "config"} <= ckpt.keys():
        raise ValueError(f"{path}: a torch file, but not a checkpoint of ctdg_train (no model and config)")
    return ckpt


def build(cls: type[torch.nn.Module], part: dict) -> torch.nn.Module:
    """`cls(**part["config"])` with the weights `part["model"]`: a checkpoint's model, or one it
    embeds. A config key an older checkpoint lacks keeps the constructor's default."""
    model = cls(**part["config"])
    model.load_state_dict(part["model"])
    return model


def load_model(path: str | os.PathLike, cls: type[torch.nn.Module]) -> tuple[torch.nn.Module, dict]:
    """A checkpoint's model (`build`), in eval mode, and the checkpoint."""
    ckpt = load(path)
    return build(cls, ckpt).eval(), ckpt
