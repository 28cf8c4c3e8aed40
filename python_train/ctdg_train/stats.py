"""What a comparison of data arms reads off its training runs (issue 13): each run's returns
from its evaluation log, and an arm's difference from another over training seeds with a
bootstrap interval, so a report can say which differences are within noise."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .checkpoint import read_log


def run_returns(log_csv: str | Path) -> dict[str, float]:
    """From an offline learner's log.csv (offline.EvalLog): `best`, the best evaluation episode
    over the whole run (the thesis' metric, §5.4.4: "the best reward achieved over all
    evaluation episodes"), `best_mean`, the best evaluation's mean, and `final`, the last
    evaluation's mean over its episodes, with its std `final_std`."""
    log = read_log(log_csv)
    if not log or not next(iter(log.values())):
        raise ValueError(f"{log_csv} has no evaluation rows")
    return {"best": max(log["eval_return_max"]), "best_mean": max(log["eval_return_mean"]),
            "final": log["eval_return_mean"][-1], "final_std": log["eval_return_std"][-1]}


@dataclass(frozen=True)
class Difference:
    """mean(arm) - mean(reference) over training seeds and its bootstrap interval."""

    mean: float
    low: float
    high: float
    level: float

    @property
    def within_noise(self) -> bool:
        """The interval holds 0: the data do not tell the two arms apart."""
        return self.low <= 0.0 <= self.high


def difference(arm: Sequence[float], reference: Sequence[float], level: float = 0.95,
               resamples: int = 10_000, seed: int = 0) -> Difference:
    """Percentile bootstrap (Efron & Tibshirani, 1993, ch. 13) of the difference of means: each
    arm's seeds are resampled with replacement, independently (arms are trained on different
    data, so seed i of one is no pair of seed i of the other), and the interval is the
    (1 - level) / 2 and (1 + level) / 2 quantiles of the resampled differences."""
    a, r = np.asarray(arm, float), np.asarray(reference, float)
    if len(a) < 2 or len(r) < 2:
        raise ValueError(f"a bootstrap over seeds needs at least 2 per arm, got {len(a)} and {len(r)}")
    rng = np.random.default_rng(seed)
    diffs = (a[rng.integers(len(a), size=(resamples, len(a)))].mean(1)
             - r[rng.integers(len(r), size=(resamples, len(r)))].mean(1))
    low, high = np.quantile(diffs, [(1 - level) / 2, (1 + level) / 2])
    return Difference(float(a.mean() - r.mean()), float(low), float(high), level)
