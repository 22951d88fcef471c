"""Optuna sweeps over tatd3's config, one module per job.

- :mod:`~tatd3.sweep.spec`: search-space files, sampler and pruner;
- :mod:`~tatd3.sweep.study`: storage, studies, trial counts and the best-trials table;
- :mod:`~tatd3.sweep.objective`: what a trial is made of (context, overrides, tags, value);
- :mod:`~tatd3.sweep.population`: a worker's slots, a trial's seeds in lockstep, dead trials;
- :mod:`~tatd3.sweep.workers`: worker processes, signals and re-queueing;
- :mod:`~tatd3.sweep.export`: ``tatd3 best``'s export and validation;
- :mod:`~tatd3.sweep.plan_train`: training a validation's plan (a population per shape);
- :mod:`~tatd3.sweep.cli`, :mod:`~tatd3.sweep.best_cli`: the ``sweep`` and ``best`` verbs.
"""

import importlib

# Where each name lives; imported on first use (PEP 562), so that ``tatd3 sweep``/``best``
# answer bad input before torch loads (the objective imports the trainer).
_HOMES = {
    "aggregate": "objective",
    "format_value": "objective",
    "SweepSpec": "spec",
    "load_spec": "spec",
    "searchable_keys": "spec",
    "DEFAULT_STORAGE": "study",
    "best_table": "study",
    "count_trials": "study",
    "load_study": "study",
}

__all__ = sorted(_HOMES)


def __getattr__(name: str):
    if name in _HOMES:
        return getattr(importlib.import_module(f"tatd3.sweep.{_HOMES[name]}"), name)
    raise AttributeError(f"module 'tatd3.sweep' has no attribute {name!r}")
