"""Publish finished runs into ``experiments/results/``: CSVs, evaluations, policy, MLflow copy.

    # one run: CSVs exported from MLflow, 100-episode evaluations, figure, policy.pt
    MLFLOW_TRACKING_URI=sqlite:///mlflow.db \\
        tatd3 publish run runs/normal_tatd3_s0 normal_tatd3_s0
    # the table of every published run, grouped by name without its _s<seed> suffix
    tatd3 publish table
    # a validation's table (tatd3 best validate=true) for the README
    tatd3 publish validation experiments/results/future_work/validation.csv
    # one figure: every seed's eval and training curves, one colour per group
    tatd3 publish figures normal_tatd3 normal_td3 normal_sb3_td3

``run`` writes ``experiments/results/<name>/`` (for a killed, unfinished run, only the
CSVs, a ``progress.json`` from its last checkpoint and the figure, and with ``--test-best``
its ``best.pt`` so far and that policy's 100-episode test, ``eval_best.json``, which
``tatd3 evaluate checkpoint=.../best.pt episodes=100`` repeats):

- ``episodes.csv``: every training episode (episode, env_step at its end, original return,
  length in agent steps, 100-episode mean), from the run's checkpoint (``final.pt``, or
  ``latest.pt`` of an unfinished run), which is its record; they equal the run's MLflow
  history except where a resume replayed differently (before every Box2D episode ran in a
  new world): then one line says so and the published copy takes the checkpoint's histories
  too. An SB3 run, with no checkpoint, is exported from its MLflow history;
- ``evals.csv``: the periodic deterministic evaluations (env_step, mean, std), the same way;
- ``eval_final.json``: the final policy over 100 deterministic episodes (seed 0);
- ``policy.pt`` and ``eval.json``: the published policy, actor weights only, and its
  100-episode evaluation (seed 0): ``tatd3 evaluate checkpoint=.../policy.pt episodes=100``
  prints the same numbers. It is the run's final or best policy (``best.pt``, the best
  periodic evaluation) or, for a run with ``train.keep_eval_policies=true``, one of the
  ``--top`` kept evaluation policies with the best training evals: whichever scores highest
  on 50 validation episodes with other seeds (``--select-episodes``), so the test episodes
  play no part in picking it (``selection.json`` records the choice);
- ``summary.json``, ``config.yaml`` and ``learning_curve.png`` from the run directory;

and copies the run's MLflow record (params, tags, every metric point) into the published store
``experiments/results/mlflow.db``, tagged ``published=<name>`` and ``published_group=<name
without _s<seed>>``, with the 100-episode test evaluations as metrics ``test/final_mean`` and
``test/policy_mean``. Publishing a name again replaces its copy. ``analysis/
paper_reproduction.ipynb`` draws from that store: ``mlflow ui --backend-store-uri
sqlite:///experiments/results/mlflow.db`` browses it.

A run dir written by ``experiments/baselines/sb3_td3.py`` has no tatd3 checkpoints: its
own ``eval.json`` (final policy, 100 episodes, seed 0) becomes ``eval_final.json``.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from tatd3.checkpoint import save_checkpoint, write_json
from tatd3.errors import UserError
from tatd3.evaluation import evaluate_checkpoint
from tatd3.publish.store import store_run
from tatd3.run import (
    BEST,
    CONFIG,
    CURVE,
    EVAL_POLICY_DIR,
    FINAL,
    MEAN_WINDOW,
    SUMMARY,
    RunPaths,
    load_state,
    policy_from_full,
    summary_of_state,
)
from tatd3.run import VALIDATION_TESTS as TESTS

# The published results of this checkout (scripts run from anywhere publish here).
RESULTS = Path(__file__).resolve().parents[2] / "experiments" / "results"
STORE = "mlflow.db"  # the published runs' MLflow store, in the results folder
EVAL_BEST = "eval_best.json"  # an unfinished run's best.pt over the test episodes (--test-best)
VALIDATION_SEED = 100_000  # policy selection episodes, disjoint from the test seeds 0..99
EPISODE_KEYS = {
    "train/episode_return": "return",
    "train/episode_length": "length",
    "train/return_mean100": "mean100",
}
EVAL_KEYS = {"eval/mean": "mean", "eval/std": "std"}


class PublishError(UserError):
    """A run that cannot be published as asked: the command prints it as one line."""


def _final_state(paths: RunPaths) -> dict | None:
    """A finished tatd3 run's full final state (None for an SB3 run, which has none)."""
    return load_state(paths.final) if paths.final.is_file() else None


def episodes_of_state(state: dict) -> pd.DataFrame:
    """A checkpoint's episodes as ``metric_frame`` gives them: env_step, return, length and
    the mean of the last 100 returns (as the trainer logs it)."""
    returns = pd.Series(state["episode_returns"], dtype=float)
    return pd.DataFrame(
        {
            "env_step": np.asarray(state["episode_end_env_steps"], dtype=int),
            "return": returns,
            "length": np.asarray(state["episode_lengths"], dtype=float),
            "mean100": returns.rolling(MEAN_WINDOW, min_periods=1).mean(),
        }
    )


def evals_of_state(state: dict) -> pd.DataFrame:
    """A checkpoint's periodic evaluations: env_step, mean, std."""
    return pd.DataFrame(
        [(e["env_step"], e["mean"], e["std"]) for e in state["evals"]],
        columns=["env_step", "mean", "std"],
    )


def metric_frame(client, run_id: str, keys: dict[str, str]) -> pd.DataFrame:
    """The run's histories of ``keys`` side by side, one row per step, renamed; without the
    points a resume superseded (``tatd3.tracking_store.live_points``), the latest at a step."""
    from tatd3.tracking_store import live_points, resume_markers

    markers = resume_markers(client, run_id)
    columns = {}
    for key, name in keys.items():
        history = live_points(client.get_metric_history(run_id, key), markers)
        history.sort(key=lambda m: (m.step, m.timestamp))
        columns[name] = pd.Series({m.step: m.value for m in history}, dtype=float)
    frame = pd.DataFrame(columns)
    frame.index.name = "env_step"
    return frame.sort_index().reset_index()


def progress_summary(state: dict) -> dict:
    """summary.json's keys for an unfinished (killed, resumable) run, from its checkpoint."""
    returns = state["episode_returns"][-100:]
    return {
        "finished": False,
        **summary_of_state(
            state,
            return_mean100=float(np.mean(returns)),
            positive_episodes_last100=int(np.sum(np.array(returns) > 0)),
        ),
    }


def kept_eval_policies(paths: RunPaths, top: int, skip_steps: set[int]) -> dict[str, Path]:
    """The ``top`` policies kept by ``train.keep_eval_policies``, by their training eval.

    Those taken at ``skip_steps`` (best.pt's and final.pt's) are the same weights as those
    files, so they are left out rather than validated twice.
    """
    kept = []
    for path in sorted(paths.eval_policies.glob("*.pt")):
        state = load_state(path)
        if state["step"] not in skip_steps:
            kept.append((state["eval_mean"], path))
    kept.sort(key=lambda item: -item[0])
    return {f"{EVAL_POLICY_DIR}/{path.name}": path for _, path in kept[:top]}


def publish_run(
    run_dir: Path,
    name: str,
    episodes: int,
    out_root: Path,
    threads: int = 1,
    select_episodes: int = 50,
    top: int = 5,
    test_best: bool = False,
) -> Path:
    """Publish ``run_dir`` as ``out_root/name`` (built aside, then swapped in) and its MLflow
    record into the published store."""
    paths = RunPaths(run_dir)
    latest = None if paths.summary.is_file() else load_state(paths.latest)
    out_root.mkdir(parents=True, exist_ok=True)
    with building(out_root / name) as out:
        _publish_into(out, name, paths, latest, episodes, threads, select_episodes, top, test_best)
    return out_root / name


@contextlib.contextmanager
def building(final: Path):
    """A fresh folder to fill, which replaces ``final`` when the block succeeds: a failed
    publish leaves the earlier copy (or nothing), never a half-written folder."""
    work = Path(tempfile.mkdtemp(dir=final.parent, prefix=f".{final.name}.", suffix=".partial"))
    work.chmod(0o755)  # a published folder, not mkdtemp's private 0700
    try:
        yield work
        old = final.with_name(f".{final.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        if final.exists():
            os.replace(final, old)
        os.replace(work, final)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _publish_into(
    out: Path,
    name: str,
    paths: RunPaths,
    latest: dict | None,
    episodes: int,
    threads: int,
    select_episodes: int,
    top: int,
    test_best: bool = False,
) -> None:
    """Everything :func:`publish_run` writes, into ``out``; ``latest`` is the checkpoint of an
    unfinished run (None for a finished one), whose ``best.pt`` ``test_best`` copies and
    tests."""
    run_dir = paths.root
    finished = latest is None
    summary = json.loads(paths.summary.read_text()) if finished else progress_summary(latest)
    client, src_uri, run_id = _source_run(name, summary)
    state = latest if latest is not None else _final_state(paths)
    frame, evals, replace = _histories(name, client, run_id, summary, state)
    frame.insert(0, "episode", np.arange(1, len(frame) + 1))
    frame["length"] = frame["length"].astype(int)
    frame.to_csv(out / "episodes.csv", index=False)
    evals.to_csv(out / "evals.csv", index=False)
    for extra in (SUMMARY, CONFIG, CURVE, TESTS):  # TESTS: a validation run's test episodes
        if (run_dir / extra).exists():
            shutil.copy2(run_dir / extra, out / extra)
    if not (out / CONFIG).exists() and state is not None and "config" in state:
        # A PBT member has no config.yaml (its values change at each exploit); its checkpoint
        # holds the config it trains with now, password masked as in config.yaml.
        (out / CONFIG).write_text(yaml.safe_dump(state["config"], sort_keys=False))
    if not finished:
        _publish_unfinished(out, paths, latest, summary, episodes, threads, test_best)
    elif paths.checkpoints.is_dir():
        _publish_policy(out, paths, state, episodes, threads, select_episodes, top)
    else:
        result = json.loads((run_dir / "eval.json").read_text())
        result["checkpoint"] = Path(result["checkpoint"]).name  # no path of this machine
        write_json(out / "eval_final.json", result)
    store_run(src_uri, run_id, name, out, out.parent / STORE, int(summary["env_steps"]), replace)


def _source_run(name: str, summary: dict):
    """The MLflow client of the store the run logged to, its URI and the run's id."""
    from mlflow.exceptions import MlflowException
    from mlflow.tracking import MlflowClient

    from tatd3.analysis import tracking_uri

    try:
        src_uri = tracking_uri()  # $MLFLOW_TRACKING_URI, else sqlite:///mlflow.db; it must exist
    except UserError as exc:
        raise PublishError(f"{name}: {exc}") from None
    client = MlflowClient(tracking_uri=src_uri)
    run_id = summary["mlflow_run_id"]
    try:
        client.get_run(run_id)
    except MlflowException:
        raise PublishError(
            f"{name}: MLflow run {run_id} is not in {src_uri}; set "
            "MLFLOW_TRACKING_URI to the store it logged to (tracking.uri in its config.yaml)"
        ) from None
    return client, src_uri, run_id


def _histories(name: str, client, run_id: str, summary: dict, state: dict | None):
    """The run's episodes and evaluations (from its checkpoint, which is its record; an SB3
    run's from MLflow), and the histories to publish instead of MLflow's where they differ."""
    # A killed run logged past its last checkpoint; publish what the checkpoint holds.
    logged, logged_evals = (
        f[f["env_step"] <= summary["env_steps"]].reset_index(drop=True)
        for f in (metric_frame(client, run_id, keys) for keys in (EPISODE_KEYS, EVAL_KEYS))
    )
    if state is None:  # an SB3 run: MLflow's record is all there is
        if len(logged) != summary["episodes"]:
            raise PublishError(
                f"{name}: MLflow has {len(logged)} episodes, summary.json {summary['episodes']}"
            )
        return logged, logged_evals, None
    # MLflow's differs where a resume replayed differently from the killed process before the
    # resumed logger checked its replay (a store written before every Box2D episode ran in a
    # new world).
    frame, evals = episodes_of_state(state), evals_of_state(state)
    stray = (set(logged["env_step"]) ^ set(frame["env_step"])) | (
        set(logged_evals["env_step"]) ^ set(evals["env_step"])
    )
    if not stray:
        return frame, evals, None
    print(f"{name}: MLflow's episode history differs from the run's checkpoint at "
          f"{len(stray)} steps (a resume before every Box2D episode ran in a new world); "
          "episodes.csv, evals.csv and the published copy follow the checkpoint",
          file=sys.stderr)  # fmt: skip
    replace = {
        key: list(zip(table["env_step"], table[col], strict=True))
        for table, keys in ((frame, EPISODE_KEYS), (evals, EVAL_KEYS))
        for key, col in keys.items()
    }
    return frame, evals, replace


def _publish_unfinished(
    out: Path,
    paths: RunPaths,
    latest: dict,
    summary: dict,
    episodes: int,
    threads: int,
    test_best: bool,
) -> None:
    """An unfinished run's ``progress.json``, figure and (``test_best``) best policy so far."""
    write_json(out / "progress.json", summary)
    if test_best and paths.best.is_file():
        # The best periodic-eval policy so far and its 100-episode test: a run that has
        # not finished still answers "how good is its best policy", and keeps it.
        shutil.copy2(paths.best, out / BEST)
        result = evaluate_checkpoint(out / BEST, episodes, seed=0, threads=threads)
        (out / "eval.json").unlink()  # what `tatd3 evaluate` writes beside the copy
        result.pop("eval_json")
        result.update(
            checkpoint=BEST,
            step=int(load_state(out / BEST)["step"]),
            best_eval_mean=summary["best_eval_mean"],
        )
        write_json(out / EVAL_BEST, result)
    from tatd3.plots import checkpoint_curve_png

    checkpoint_curve_png(
        latest,
        out / "learning_curve.png",
        title=f"{summary['env_id']}  n_actors={summary['n_actors']}  seed={summary['seed']}"
        f"  (unfinished: {summary['env_steps']:,} frames)",
    )


def _publish_policy(
    out: Path,
    paths: RunPaths,
    state: dict,
    episodes: int,
    threads: int,
    select_episodes: int,
    top: int,
) -> None:
    """A finished run's ``policy.pt``: its final, best or a kept policy, whichever scores
    highest on validation episodes; and the test evaluations of it and of the final one."""
    work = out / "candidates"
    work.mkdir(exist_ok=True)
    candidates = {FINAL: work / FINAL, BEST: work / BEST}
    final = policy_from_full(state)  # the run's final.pt, loaded above
    save_checkpoint(candidates[FINAL], final)
    shutil.copy2(paths.best, candidates[BEST])
    skip = {final["step"], load_state(paths.best)["step"]}
    candidates.update(kept_eval_policies(paths, top, skip))
    # Pick the published policy on validation episodes (seeds VALIDATION_SEED + k), then
    # report it on the test episodes (seeds 0..episodes-1) that `tatd3 evaluate` uses.
    validation = {
        policy: evaluate_checkpoint(path, select_episodes, VALIDATION_SEED, threads=threads)
        for policy, path in candidates.items()
    }
    chosen = max(validation, key=lambda policy: validation[policy]["mean"])
    tests = {
        policy: evaluate_checkpoint(candidates[policy], episodes, seed=0, threads=threads)
        for policy in dict.fromkeys((FINAL, chosen))
    }
    selection = {
        "selected": chosen,
        "validation_seed": VALIDATION_SEED,
        "validation_episodes": select_episodes,
        "validation_means": {policy: v["mean"] for policy, v in validation.items()},
    }
    for policy, result in tests.items():
        result.pop("eval_json")
        result["checkpoint"] = policy
    write_json(out / "eval_final.json", tests[FINAL])
    shutil.copy2(candidates[chosen], out / "policy.pt")
    # eval.json is what `tatd3 evaluate checkpoint=policy.pt` writes (and rewrites) beside
    # the policy; how the policy was picked goes in selection.json.
    write_json(out / "eval.json", {**tests[chosen], "policy.pt": chosen})
    write_json(out / "selection.json", {"policy.pt": chosen, **selection})
    shutil.rmtree(work)
