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
- Sequential (``seeds=auto``): blocks of seeds are added and each arm is looked at after
  each block; alpha is split evenly across the planned looks (Bonferroni), and an arm stops
  when its interval excludes 0, or for futility (:func:`sequential_decision`).
"""

from __future__ import annotations

import numpy as np
from scipy import stats

BOOTSTRAP = 10_000


def iqm(values) -> float:
    return float(stats.trim_mean(np.asarray(values, dtype=float), 0.25))


def bootstrap_diff(
    arm, control, reps: int = BOOTSTRAP, seed: int = 0, level: float = 0.95
) -> tuple[float, float]:
    """A ``level`` percentile interval of mean(arm) - mean(control), each resampled on its
    own (95% by default)."""
    rng = np.random.default_rng(seed)
    a, c = np.asarray(arm, dtype=float), np.asarray(control, dtype=float)
    means_a = rng.choice(a, size=(reps, a.size), replace=True).mean(axis=1)
    means_c = rng.choice(c, size=(reps, c.size), replace=True).mean(axis=1)
    tail = 100 * (1 - level) / 2
    low, high = np.percentile(means_a - means_c, [tail, 100 - tail])
    return float(low), float(high)


def look_level(looks: int, alpha: float = 0.05) -> float:
    """The two-sided level of each look's interval when ``alpha`` is split evenly (Bonferroni)
    across ``looks`` planned looks: the chance that any look of a null arm clears 0 is at most
    ``alpha``."""
    return 1 - alpha / looks


def sequential_decision(
    arm, control, level: float, max_seeds: int, maximize: bool = True
) -> tuple[str | None, float, float]:
    """After a look at ``len(arm)`` seeds (the control's the same seeds): ``better`` or
    ``worse`` where the ``level`` bootstrap interval of the difference excludes 0; else
    ``max_seeds`` where no seeds are left to add; else ``futility`` where the difference seen,
    if it held, would not clear the bound by ``max_seeds`` (the interval's half-width scaled
    by sqrt(n / max_seeds), as a mean's interval narrows); else None (add a block). With the
    interval."""
    low, high = bootstrap_diff(arm, control, level=level)
    if low > 0 or high < 0:
        return ("better" if (low > 0) == maximize else "worse"), low, high
    n = len(arm)
    if n >= max_seeds:
        return "max_seeds", low, high
    diff = float(np.mean(arm) - np.mean(control))
    if abs(diff) <= (high - low) / 2 * np.sqrt(n / max_seeds):
        return "futility", low, high
    return None, low, high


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
