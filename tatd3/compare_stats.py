"""The statistics of ``tatd3 compare``: one number per seed and config, an arm against the
control, the way the field reports it (Agarwal et al., "Deep RL at the Edge of the
Statistical Precipice", NeurIPS 2021, and its library rliable).

- IQM: the mean of the middle 50% of the seeds' values (``scipy.stats.trim_mean`` at 0.25).
- The difference of means, arm minus control, with a 95% percentile bootstrap interval,
  stratified: each config's seeds are resampled on their own (with one task, rliable's
  stratified bootstrap is this).
- Where the two configs' per-seed values correlate (Pearson r > 0 on the shared seeds), the
  paired t interval too: pairing helps only then.
- The probability of improvement, P(X > Y) + P(X = Y) / 2 over every pair of an arm's seed
  X and a control's seed Y (the Mann-Whitney U statistic over n x m).
- For a success rate (the share of seeds at or above a threshold), Fisher's exact test.
"""

from __future__ import annotations

import numpy as np
from scipy import stats

BOOTSTRAP = 10_000


def iqm(values) -> float:
    return float(stats.trim_mean(np.asarray(values, dtype=float), 0.25))


def bootstrap_diff(arm, control, reps: int = BOOTSTRAP, seed: int = 0) -> tuple[float, float]:
    """A 95% percentile interval of mean(arm) - mean(control), each resampled on its own."""
    rng = np.random.default_rng(seed)
    a, c = np.asarray(arm, dtype=float), np.asarray(control, dtype=float)
    means_a = rng.choice(a, size=(reps, a.size), replace=True).mean(axis=1)
    means_c = rng.choice(c, size=(reps, c.size), replace=True).mean(axis=1)
    low, high = np.percentile(means_a - means_c, [2.5, 97.5])
    return float(low), float(high)


def probability_of_improvement(arm, control) -> float:
    """P(X > Y) + P(X = Y) / 2, X an arm's seed and Y a control's (larger is better)."""
    a, c = np.asarray(arm, dtype=float), np.asarray(control, dtype=float)
    wins = (a[:, None] > c[None, :]).sum() + 0.5 * (a[:, None] == c[None, :]).sum()
    return float(wins / (a.size * c.size))


def paired_t(arm, control) -> tuple[float, float, float, float] | None:
    """Pearson r of the paired values, and the paired t test's 95% interval and p-value,
    where r > 0 (else None: pairing gains nothing, the bootstrap interval stands alone)."""
    a, c = np.asarray(arm, dtype=float), np.asarray(control, dtype=float)
    if a.size < 3 or np.std(a) == 0 or np.std(c) == 0:
        return None
    r = float(np.corrcoef(a, c)[0, 1])
    if not r > 0:
        return None
    test = stats.ttest_rel(a, c)
    ci = test.confidence_interval(0.95)
    return r, float(ci.low), float(ci.high), float(test.pvalue)


def fisher(successes_arm: int, n_arm: int, successes_control: int, n_control: int) -> float:
    """Fisher's exact test's two-sided p-value on two success counts."""
    table = [[successes_arm, n_arm - successes_arm],
             [successes_control, n_control - successes_control]]  # fmt: skip
    return float(stats.fisher_exact(table).pvalue)
