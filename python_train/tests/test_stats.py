"""The arm comparison's arithmetic: returns from a run's log, bootstrap intervals over seeds."""

import itertools

import numpy as np
import pytest

from ctdg_train.offline import EvalLog
from ctdg_train.stats import difference, run_returns


def test_run_returns_reads_best_and_final(tmp_path):
    log = EvalLog(tmp_path)
    for step, mean, std, lo, hi in [(10, -500, 0, -500, -500), (20, -300, 50, -420, -150), (30, -350, 20, -380, -310)]:
        log.write(step=step, loss=1.0, q_mean=0.0, eval_return_mean=float(mean), eval_return_std=float(std),
                  eval_return_min=float(lo), eval_return_max=float(hi), seconds=1.0)
    log.close("test")
    assert run_returns(tmp_path / "log.csv") == {"best": -150.0, "best_mean": -300.0, "final": -350.0,
                                                 "final_std": 20.0}


@pytest.mark.parametrize("text", ["", "step,loss,q_mean,eval_return_mean\n"])
def test_run_returns_refuses_a_log_without_evaluations(tmp_path, text):
    (tmp_path / "log.csv").write_text(text)
    with pytest.raises(ValueError, match="has no evaluation rows"):
        run_returns(tmp_path / "log.csv")


def test_a_difference_every_resample_agrees_on_is_not_noise():
    d = difference([3.0, 3.0, 3.0], [1.0, 1.0])
    assert (d.mean, d.low, d.high, d.within_noise) == (2.0, 2.0, 2.0, False)


def test_interval_of_two_seeds_by_hand():
    """arm {0, 2}: its resampled mean is 0, 1 or 2 with probabilities 1/4, 1/2, 1/4; the
    reference {1, 1} always 1. So the difference is -1, 0 or 1, and the 95% interval [-1, 1]."""
    d = difference([0.0, 2.0], [1.0, 1.0], resamples=20_000)
    assert (d.mean, d.low, d.high, d.within_noise) == (0.0, -1.0, 1.0, True)


def test_interval_matches_the_exact_bootstrap_distribution():
    """Three seeds per arm: all 27 x 27 equally likely resamples, enumerated, give the exact
    bootstrap quantiles that the Monte Carlo interval estimates."""
    arm, ref = [5.0, 1.0, 3.5], [0.5, 2.0, -1.0]
    means = lambda xs: np.array([np.mean(c) for c in itertools.product(xs, repeat=3)])
    exact = (means(arm)[:, None] - means(ref)[None, :]).ravel()
    lo, hi = np.quantile(exact, [0.025, 0.975])
    d = difference(arm, ref, resamples=200_000, seed=1)
    assert d.mean == pytest.approx(np.mean(arm) - np.mean(ref))
    assert d.low == pytest.approx(lo, abs=0.1) and d.high == pytest.approx(hi, abs=0.1)
    d90 = difference(arm, ref, level=0.9, resamples=200_000, seed=1)
    assert d.low < d90.low < d90.high < d.high


def test_one_seed_has_no_interval():
    with pytest.raises(ValueError, match="at least 2 per arm, got 1 and 3"):
        difference([1.0], [1.0, 2.0, 3.0])
