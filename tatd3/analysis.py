"""MLflow into pandas: runs, metric histories, curves across seeds and summary tables.

The notebooks in ``analysis/`` and ``tatd3 report`` use these functions. They read the store
named by ``MLFLOW_TRACKING_URI`` (default ``sqlite:///mlflow.db``).
"""

from __future__ import annotations

import os
from collections.abc import Iterable

import numpy as np
import pandas as pd

from tatd3.config import DEFAULT_TRACKING_URI
from tatd3.errors import UserError
from tatd3.masking import mask_uri, sqlite_file
from tatd3.run import SOLVED_THRESHOLD, episodes_to_threshold

# The seed paper's claim per env (a 100-episode training mean of ``score`` by ``episode``) and
# the reference a policy is held to there; the notebooks' goals and tatd3 publish's
# figures draw both.
MILESTONES = {
    "BipedalWalker-v3": {
        "episode": 300,
        "score": SOLVED_THRESHOLD,
        "claim": "average ~300 by episode ~300",
        "reference": SOLVED_THRESHOLD,
        "reference_label": "solved: 300",
    },
    "BipedalWalkerHardcore-v3": {
        "episode": 800,
        "score": 0.0,
        "claim": "positive by ~800 of 1200",
        "reference": 235.0,
        "reference_label": "rl-zoo TQC: 235 after 2M steps",
    },
}

EVAL = "eval/mean"
EPISODE = "train/episode_return"
BATCH_RUNS = 100  # run ids per bulk history request (the MLflow server's limit)


def tracking_uri(uri: str | None = None) -> str:
    """The store to read: ``uri``, else ``$MLFLOW_TRACKING_URI``, else ``sqlite:///mlflow.db``."""
    uri = uri or os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI
    path = sqlite_file(uri)
    if path is not None and not path.is_file():
        raise UserError(
            f"no MLflow store at {mask_uri(uri)} (run tatd3 train first, or set "
            "MLFLOW_TRACKING_URI)"
        )
    elif uri.startswith(("http://", "https://")):
        from tatd3.tracking_uri import check_reachable, configure_mlflow_env

        configure_mlflow_env(uri)
        check_reachable(uri)  # a server that is down or refuses us: one line, masked
    return uri


def _quote(value: str) -> str:
    return "'" + str(value).replace("'", "\\'") + "'"


def load_runs(
    experiment: str | None = None,
    study: str | None = None,
    group: str | None = None,
    params: dict[str, object] | None = None,
    tags: dict[str, str] | None = None,
    include_sweep_parents: bool = False,
    include_trials: bool | None = None,
    uri: str | None = None,
) -> pd.DataFrame:
    """One row per run: ``run_id``, status, ``params.*``, ``tags.*`` and final ``metrics.*``.

    Filters: experiment name, the ``study`` tag (sweep trials), the ``group`` tag, exact
    param values (``{"agent.n_actors": 2}``) and any other tags. Sweep trials (runs tagged
    with a study) are left out unless ``study`` is given or ``include_trials=True``.
    """
    import mlflow

    uri = tracking_uri(uri)
    client = mlflow.tracking.MlflowClient(tracking_uri=uri)
    if experiment:
        exp = client.get_experiment_by_name(experiment)
        if exp is None:
            names = [e.name for e in client.search_experiments()]
            raise UserError(f"experiment={experiment!r} not found; experiments: {', '.join(names)}")
        exp_ids = [exp.experiment_id]
    else:
        exp_ids = [e.experiment_id for e in client.search_experiments()]
    every_tag = {**(tags or {}), **({"study": study} if study else {}),
                 **({"group": group} if group else {})}  # fmt: skip
    clauses = [f"tags.`{key}` = {_quote(value)}" for key, value in every_tag.items()]
    clauses += [f"params.`{key}` = {_quote(value)}" for key, value in (params or {}).items()]
    mlflow.set_tracking_uri(uri)
    runs = mlflow.search_runs(
        experiment_ids=exp_ids, filter_string=" and ".join(clauses), output_format="pandas"
    )
    if not include_sweep_parents and "tags.role" in runs:
        runs = runs[runs["tags.role"] != "sweep"]
    if include_trials is None:
        include_trials = study is not None
    if not include_trials and "tags.study" in runs:
        runs = runs[runs["tags.study"].isna()]
    if runs.empty:
        what = ", ".join(clauses) or "any filter"
        raise UserError(f"no runs in {mask_uri(uri)} match {what}")
    return runs.reset_index(drop=True)


def _bulk_store(uri: str):
    from mlflow.tracking._tracking_service.utils import _get_store

    store = _get_store(uri)
    return store if hasattr(store, "get_metric_history_bulk") else None


def load_histories(
    run_ids: Iterable[str], keys: Iterable[str] = (EVAL, EPISODE), uri: str | None = None
) -> pd.DataFrame:
    """Long-format metric histories: columns ``run_id, key, step, value``.

    Fetched per metric key for up to 100 runs at a time (bulk queries), not run by run.
    Points that a resume superseded (a killed process's, after its checkpoint, where the
    resumed run's replay differed: ``tatd3.tracking.RESUMED_KEY``) are left out.
    """
    import mlflow

    from tatd3.tracking_store import RESUMED_KEY, live_points

    uri = tracking_uri(uri)
    run_ids = list(run_ids)
    store = _bulk_store(uri)
    client = mlflow.tracking.MlflowClient(tracking_uri=uri)

    def fetch(key: str, chunk: list[str]) -> list:
        if store is not None:
            return list(store.get_metric_history_bulk(chunk, key, max_results=10**7))
        # A store without the bulk call: one request per run.
        return [
            _RunPoint(run_id, m.step, m.timestamp, m.value)
            for run_id in chunk
            for m in client.get_metric_history(run_id, key)
        ]

    rows = []
    for i in range(0, len(run_ids), BATCH_RUNS):
        chunk = run_ids[i : i + BATCH_RUNS]
        markers: dict[str, list[tuple[int, int]]] = {}
        for m in fetch(RESUMED_KEY, chunk):
            markers.setdefault(m.run_id, []).append((m.step, m.timestamp))
        for key in keys:
            points = fetch(key, chunk)
            if markers:
                points = [
                    p
                    for run_id, mine in _by_run(points).items()
                    for p in live_points(mine, markers.get(run_id, []))
                ]
            rows.extend((m.run_id, key, m.step, m.timestamp, m.value) for m in points)
    frame = pd.DataFrame(rows, columns=["run_id", "key", "step", "timestamp", "value"])
    frame = frame.sort_values(["run_id", "key", "step", "timestamp"])
    # One value per step: a point logged twice at a step counts as its latest.
    frame = frame.drop_duplicates(["run_id", "key", "step"], keep="last")
    return frame.drop(columns="timestamp").reset_index(drop=True)


class _RunPoint:
    __slots__ = ("run_id", "step", "timestamp", "value")

    def __init__(self, run_id: str, step: int, timestamp: int, value: float) -> None:
        self.run_id, self.step, self.timestamp, self.value = run_id, step, timestamp, value


def _by_run(points: list) -> dict[str, list]:
    out: dict[str, list] = {}
    for p in points:
        out.setdefault(p.run_id, []).append(p)
    return out


def require_metric(history: pd.DataFrame, key: str) -> pd.DataFrame:
    """Rows of ``key``, or a one-line error naming the metrics that exist."""
    rows = history[history["key"] == key]
    if rows.empty:
        have = sorted(history["key"].unique())
        raise UserError(f"no run has metric {key!r}; metrics present: {', '.join(have) or 'none'}")
    return rows


def group_labels(runs: pd.DataFrame, group_by: str) -> pd.Series:
    """The label of each run for ``group_by`` (a param such as ``agent.n_actors`` or a tag)."""
    for column in (f"params.{group_by}", f"tags.{group_by}", group_by):
        if column in runs:
            return runs[column].fillna("none").astype(str)
    raise UserError(f"group_by={group_by!r} is neither a param nor a tag of these runs")


def bootstrap_mean_ci(values, level: float = 0.95, n: int = 2000, seed: int = 0):
    """Mean and percentile-bootstrap interval of the mean."""
    arr = np.asarray(values, dtype=float)
    arr = arr[np.isfinite(arr)]
    if len(arr) == 0:
        return np.nan, np.nan, np.nan
    if len(arr) == 1:
        return float(arr[0]), float(arr[0]), float(arr[0])
    means = np.random.default_rng(seed).choice(arr, (n, len(arr))).mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(arr.mean()), float(lo), float(hi)


PAIRED_TEST = "paired t-test (scipy.stats.ttest_rel), two-sided; 95% t interval"


def paired_difference(a, b, level: float = 0.95) -> dict:
    """``a - b`` over paired runs (the same seeds): the mean difference, its t interval at
    ``level`` and the two-sided paired t-test's p-value (``scipy.stats.ttest_rel``); ``n``
    pairs. Fewer than 2 pairs: no interval and no p-value (NaN)."""
    from scipy import stats

    d = np.asarray(a, dtype=float) - np.asarray(b, dtype=float)
    n = len(d)
    mean = float(d.mean()) if n else np.nan
    out = {"mean": mean, "low": np.nan, "high": np.nan, "p": np.nan, "n": n}
    if n < 2:
        return out
    se = float(d.std(ddof=1)) / np.sqrt(n)
    if se == 0.0:  # every pair differs by the same amount: no spread to test against
        return {**out, "low": mean, "high": mean, "p": 1.0 if mean == 0 else 0.0}
    half = float(stats.t.ppf((1 + level) / 2, n - 1)) * se
    p = float(stats.ttest_rel(np.asarray(a, float), np.asarray(b, float)).pvalue)
    return {**out, "low": mean - half, "high": mean + half, "p": p}


def first_reached(points, threshold: float = SOLVED_THRESHOLD):
    """The step (frames) of the first ``(step, value)`` point at or above ``threshold``, in
    the order given; None if none is."""
    return next((step for step, value in points if value >= threshold), None)


def median_reached(values) -> float | None:
    """The median over every run of a first-hit value (frames, episodes), a run that never
    got there counting as never (``None`` or NaN: infinitely late); ``None`` when the median
    run never got there. A median over only the runs that got there would flatter a config
    that one seed in five solved.
    """
    arr = np.array(
        [np.inf if v is None or (isinstance(v, float) and np.isnan(v)) else v for v in values],
        dtype=float,
    )
    if len(arr) == 0:
        return None
    med = float(np.median(arr))
    return None if np.isinf(med) else med


def iqm(values) -> float:
    """Interquartile mean (rliable's recommended aggregate for few runs)."""
    arr = np.sort(np.asarray(values, dtype=float))
    if len(arr) == 0:
        return np.nan
    lo, hi = int(np.floor(0.25 * len(arr))), int(np.ceil(0.75 * len(arr)))
    return float(arr[lo:hi].mean()) if hi > lo else float(arr.mean())


def curves(
    runs: pd.DataFrame,
    history: pd.DataFrame,
    key: str = EVAL,
    group_by: str = "agent.n_actors",
    points: int = 50,
) -> pd.DataFrame:
    """Per group: mean, 95% bootstrap interval and IQM across runs on a common step grid.

    Each run's curve is interpolated onto the grid (up to the shortest run of the group,
    so no run is extrapolated).
    """
    rows = require_metric(history, key)
    labels = dict(zip(runs["run_id"], group_labels(runs, group_by)))
    out = []
    for label in sorted(set(labels.values())):
        members = [r for r, lab in labels.items() if lab == label]
        series = [rows[rows["run_id"] == r].sort_values("step") for r in members]
        series = [s for s in series if len(s)]
        if not series:
            continue
        start = max(s["step"].iloc[0] for s in series)
        end = min(s["step"].iloc[-1] for s in series)
        grid = np.linspace(start, end, points) if end > start else np.array([end])
        values = np.stack([np.interp(grid, s["step"], s["value"]) for s in series])
        for j, step in enumerate(grid):
            mean, lo, hi = bootstrap_mean_ci(values[:, j])
            out.append(
                {
                    "group": f"{group_by}={label}",
                    "step": step,
                    "mean": mean,
                    "ci_low": lo,
                    "ci_high": hi,
                    "iqm": iqm(values[:, j]),
                    "runs": len(series),
                }
            )
    return pd.DataFrame(out)


def summary_table(
    runs: pd.DataFrame, history: pd.DataFrame, group_by: str = "agent.n_actors"
) -> pd.DataFrame:
    """Per group: final eval mean ± 95% CI, IQM, best eval, episodes to 300 (the median run's,
    NaN when the median run never got there) and wall time."""
    evals = require_metric(history, EVAL)
    labels = group_labels(runs, group_by)
    rows = []
    for label in sorted(labels.unique()):
        group = runs[labels == label]
        finals, bests, episodes, walls = [], [], [], []
        for _, run in group.iterrows():
            e = evals[evals["run_id"] == run["run_id"]].sort_values("step")
            if e.empty:
                continue
            finals.append(e["value"].iloc[-1])
            bests.append(e["value"].max())
            ep = history[(history["run_id"] == run["run_id"]) & (history["key"] == EPISODE)]
            episodes.append(episodes_to_threshold(list(ep["value"]), SOLVED_THRESHOLD))
            if pd.notna(run.get("end_time")) and pd.notna(run.get("start_time")):
                walls.append((run["end_time"] - run["start_time"]).total_seconds())
        mean, lo, hi = bootstrap_mean_ci(finals)
        median_episode = median_reached(episodes)  # a run that never got there: never
        rows.append(
            {
                group_by: label,
                "runs": len(finals),
                "final_eval_mean": mean,
                "ci_low": lo,
                "ci_high": hi,
                "final_eval_iqm": iqm(finals),
                "best_eval": float(np.max(bests)) if bests else np.nan,
                "episodes_to_300": np.nan if median_episode is None else median_episode,
                "runs_reaching_300": sum(e is not None for e in episodes),
                "wall_s": float(np.mean(walls)) if walls else np.nan,
            }
        )
    return pd.DataFrame(rows)


Evals = list[tuple[float, float]]  # one run's (env frames, eval mean), in order


def run_evals(history: pd.DataFrame, run_ids: Iterable[str], key: str = EVAL) -> list[Evals]:
    """Each run's evaluations from MLflow histories (``load_histories``), as (frames, mean)."""
    out = []
    for run_id in run_ids:
        e = history[(history["run_id"] == run_id) & (history["key"] == key)].sort_values("step")
        out.append(list(zip(e["step"].astype(float), e["value"].astype(float), strict=True)))
    return out


def cut_evals(evals: Evals, frames: float) -> Evals:
    """A run's evaluations as if it had stopped at ``frames`` env frames."""
    return [(f, v) for f, v in evals if f <= frames]


def eval_group_row(name: str, runs: list[Evals], frames: list[float] | None = None) -> dict:
    """One group of runs in a side-by-side table (PBT against a static config): runs, env
    frames per run (median) and in all, final evaluation (median, IQM, min), best
    evaluation (median), runs whose evaluation reached 300 and the median frames to the
    first such evaluation (over every run, one that never got there counting as never).

    ``frames``: each run's env frames (default: its last evaluation's).
    """
    runs = [r for r in runs if r]
    if not runs:
        raise UserError(f"{name}: no run has an evaluation")
    frames = frames if frames is not None else [r[-1][0] for r in runs]
    finals = [r[-1][1] for r in runs]
    firsts = [first_reached(r) for r in runs]
    return {
        "group": name,
        "runs": len(runs),
        "env_frames_per_run": int(np.median(frames)),
        "env_frames_total": int(np.sum(frames)),
        "final_eval_median": float(np.median(finals)),
        "final_eval_iqm": iqm(finals),
        "final_eval_min": float(np.min(finals)),
        "best_eval_median": float(np.median([max(v for _, v in r) for r in runs])),
        "runs_reaching_300": sum(f is not None for f in firsts),
        "frames_to_eval_300_median": median_reached(firsts),
    }


def mean100_at(returns, episode: int, window: int = 100) -> float:
    """The training mean of the ``window`` episodes ending at ``episode`` (1-based); NaN when
    the run has fewer episodes."""
    returns = list(returns)
    if episode > len(returns) or episode < 1:
        return np.nan
    return float(np.mean(returns[max(0, episode - window) : episode]))


def seed_table(
    runs: pd.DataFrame,
    history: pd.DataFrame,
    group_by: str = "agent.n_actors",
    threshold: float = SOLVED_THRESHOLD,
    at_episodes: Iterable[int] = (300,),
) -> pd.DataFrame:
    """One row per run, the issue's per-seed figures: episodes to a 100-episode training mean
    of ``threshold``, the training mean at ``at_episodes``, env frames to the first eval of
    ``threshold`` (with the eval's episodes), the best and last eval, and the published test
    evaluations (``test/policy_mean``, ``test/final_mean``) where the run has them.
    NaN means not reached (or not logged)."""
    labels = group_labels(runs, group_by)
    at_episodes = list(at_episodes)
    rows = []
    for label, (_, run) in zip(labels, runs.iterrows(), strict=True):
        mine = history[history["run_id"] == run["run_id"]]
        returns = list(mine[mine["key"] == EPISODE].sort_values("step")["value"])
        evals = mine[mine["key"] == EVAL].sort_values("step")
        first = first_reached(zip(evals["step"], evals["value"], strict=True), threshold)
        reached = episodes_to_threshold(returns, threshold)
        row = {
            group_by: label,
            "seed": run.get("params.train.seed"),
            "episodes": len(returns),
            f"episodes_to_{threshold:g}": np.nan if reached is None else float(reached),
        }
        for n in at_episodes:
            row[f"mean100_at_{n}"] = mean100_at(returns, n)
        row[f"frames_to_eval_{threshold:g}"] = np.nan if first is None else float(first)
        row["eval_episodes"] = run.get("params.train.eval_episodes")
        row["best_eval"] = float(evals["value"].max()) if len(evals) else np.nan
        row["last_eval"] = float(evals["value"].iloc[-1]) if len(evals) else np.nan
        for key in ("test/policy_mean", "test/final_mean"):
            value = run.get(f"metrics.{key}")
            row[key] = float(value) if value is not None and pd.notna(value) else np.nan
        rows.append(row)
    return pd.DataFrame(rows)


def plot_curves(table: pd.DataFrame, ax=None, title: str = "", ylabel: str = "return"):
    """Mean with shaded 95% interval per group (and the 300 'solved' line).

    Without ``ax`` it draws on a new pyplot figure, for a notebook to show inline.
    """
    if ax is None:
        import matplotlib.pyplot as plt

        _, ax = plt.subplots(figsize=(8, 4.5))
    for label, g in table.groupby("group"):
        line = ax.plot(g["step"], g["mean"], label=f"{label} (n={int(g['runs'].iloc[0])})")[0]
        ax.fill_between(g["step"], g["ci_low"], g["ci_high"], alpha=0.2, color=line.get_color())
    ax.axhline(
        SOLVED_THRESHOLD, color="tab:green", ls="--", lw=1, label=f"solved ({SOLVED_THRESHOLD:g})"
    )
    ax.set_xlabel("env step")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return ax


def markdown_table(frame: pd.DataFrame, digits: int = 1) -> str:
    """A DataFrame as a GitHub markdown table (no extra dependency)."""
    cols = list(frame.columns)

    def fmt(v):
        if isinstance(v, float):
            return "-" if np.isnan(v) else f"{v:.{digits}f}"
        return str(v)

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in frame.itertuples(False)]
    return "\n".join(lines)
