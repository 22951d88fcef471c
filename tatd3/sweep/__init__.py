"""Optuna sweeps over tatd3's config, one module per job.

- :mod:`~tatd3.sweep.spec`: search-space files, sampler and pruner;
- :mod:`~tatd3.sweep.study`: storage, studies, trial counts and the best-trials table;
- :mod:`~tatd3.sweep.objective`: one trial = ``train(cfg, report=...)`` per seed;
- :mod:`~tatd3.sweep.workers`: worker processes, signals and re-queueing;
- :mod:`~tatd3.sweep.export`: ``tatd3 best``'s export and validation;
- :mod:`~tatd3.sweep.cli`: the ``sweep`` and ``best`` verbs.
"""

from tatd3.sweep.objective import aggregate, format_value
from tatd3.sweep.spec import SweepSpec, load_spec, searchable_keys
from tatd3.sweep.study import DEFAULT_STORAGE, best_table, count_trials, load_study

__all__ = [
    "DEFAULT_STORAGE",
    "SweepSpec",
    "aggregate",
    "best_table",
    "count_trials",
    "format_value",
    "load_spec",
    "load_study",
    "searchable_keys",
]
