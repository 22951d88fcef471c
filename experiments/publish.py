"""Publish finished runs into ``experiments/results/`` and build the README results table.

    # one run: CSVs exported from MLflow, 100-episode evaluations, figure, policy.pt
    MLFLOW_TRACKING_URI=sqlite:///mlflow.db \\
        python experiments/publish.py run runs/normal_tatd3_s0 normal_tatd3_s0
    # the table of every published run, grouped by name without its _s<seed> suffix
    python experiments/publish.py table
    # a validation's table (tatd3 best validate=true) for the README
    python experiments/publish.py validation experiments/results/future_work/validation.csv
    # one figure: every seed's eval and training curves, one colour per group
    python experiments/publish.py figures normal_tatd3 normal_td3 normal_sb3_td3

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

import argparse
import contextlib
import fcntl
import json
import os
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from tatd3.analysis import MILESTONES
from tatd3.checkpoint import save_checkpoint, write_json
from tatd3.evaluation import evaluate_checkpoint
from tatd3.masking import mask_uri
from tatd3.run import (
    BEST,
    CONFIG,
    CURVE,
    EVAL_POLICY_DIR,
    FINAL,
    MEAN_WINDOW,
    SOLVED_THRESHOLD,
    SUMMARY,
    RunPaths,
    load_state,
    policy_from_full,
    summary_of_state,
)
from tatd3.run import VALIDATION_PLAN as PLAN  # not tatd3.sweep.export's: no optuna import
from tatd3.run import VALIDATION_TESTS as TESTS

RESULTS = Path(__file__).resolve().parent / "results"
STORE = "mlflow.db"  # the published runs' MLflow store, in the results folder
EVAL_BEST = "eval_best.json"  # an unfinished run's best.pt over the test episodes (--test-best)
VALIDATION_SEED = 100_000  # policy selection episodes, disjoint from the test seeds 0..99
EPISODE_KEYS = {
    "train/episode_return": "return",
    "train/episode_length": "length",
    "train/return_mean100": "mean100",
}


EVAL_KEYS = {"eval/mean": "mean", "eval/std": "std"}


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
    points a resume superseded (``tatd3.tracking.live_points``), the latest at a step."""
    from tatd3.tracking import live_points, resume_markers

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
    from mlflow.exceptions import MlflowException
    from mlflow.tracking import MlflowClient

    from tatd3.analysis import tracking_uri
    from tatd3.errors import UserError

    run_dir = paths.root
    finished = latest is None
    summary = json.loads(paths.summary.read_text()) if finished else progress_summary(latest)
    try:
        src_uri = tracking_uri()  # $MLFLOW_TRACKING_URI, else sqlite:///mlflow.db; it must exist
    except UserError as exc:
        raise SystemExit(f"{name}: {exc}") from None
    client = MlflowClient(tracking_uri=src_uri)
    run_id = summary["mlflow_run_id"]
    try:
        client.get_run(run_id)
    except MlflowException:
        raise SystemExit(
            f"{name}: MLflow run {run_id} is not in {mask_uri(src_uri)}; set "
            "MLFLOW_TRACKING_URI to the store it logged to (tracking.uri in its config.yaml)"
        ) from None
    # A killed run logged past its last checkpoint; publish what the checkpoint holds.
    logged, logged_evals = (
        f[f["env_step"] <= summary["env_steps"]].reset_index(drop=True)
        for f in (metric_frame(client, run_id, keys) for keys in (EPISODE_KEYS, EVAL_KEYS))
    )
    state = latest if latest is not None else _final_state(paths)
    replace = None
    if state is None:  # an SB3 run: MLflow's record is all there is
        frame, evals = logged, logged_evals
        if len(frame) != summary["episodes"]:
            raise SystemExit(
                f"{name}: MLflow has {len(frame)} episodes, summary.json {summary['episodes']}"
            )
    else:
        # The run's checkpoint is its record. MLflow's differs where a resume replayed
        # differently from the killed process before the resumed logger checked its replay
        # (a store written before 2026-12-16; before every Box2D episode ran in a new world).
        frame, evals = episodes_of_state(state), evals_of_state(state)
        stray = (set(logged["env_step"]) ^ set(frame["env_step"])) | (
            set(logged_evals["env_step"]) ^ set(evals["env_step"])
        )
        if stray:
            print(f"{name}: MLflow's episode history differs from the run's checkpoint at "
                  f"{len(stray)} steps (a resume before every Box2D episode ran in a new world); "
                  "episodes.csv, evals.csv and the published copy follow the checkpoint",
                  file=sys.stderr)  # fmt: skip
            replace = {
                key: list(zip(table["env_step"], table[col], strict=True))
                for table, keys in ((frame, EPISODE_KEYS), (evals, EVAL_KEYS))
                for key, col in keys.items()
            }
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
    elif paths.checkpoints.is_dir():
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
    else:
        result = json.loads((run_dir / "eval.json").read_text())
        result["checkpoint"] = Path(result["checkpoint"]).name  # no path of this machine
        write_json(out / "eval_final.json", result)
    store_run(src_uri, run_id, name, out, out.parent / STORE, int(summary["env_steps"]), replace)


def group_of(name: str) -> str:
    return re.sub(r"_s\d+$", "", name)


@contextlib.contextmanager
def editing(store: Path):
    """The URI of a copy of the published store; renamed over it when the block succeeds, so
    a crash leaves the old store. Each edit gets its own file name: MLflow keeps one engine
    per URI, which would still point at the file of an earlier edit. One edit at a time (a
    lock beside the store): two publishes side by side would each copy the store and the
    later rename would drop the other's run."""
    with open(store.with_name(f".{store.name}.lock"), "w") as lock:  # closing lets it go
        fcntl.flock(lock, fcntl.LOCK_EX)
        fd, name = tempfile.mkstemp(dir=store.parent, prefix=f"{store.name}.", suffix=".partial")
        os.close(fd)
        partial = Path(name)
        try:
            if store.is_file():
                shutil.copy2(store, partial)
            else:
                partial.unlink()
            yield f"sqlite:///{partial}"
            os.replace(partial, store)
        finally:
            partial.unlink(missing_ok=True)


def _unpublish(client, name: str) -> None:
    for exp in client.search_experiments():
        for old in client.search_runs([exp.experiment_id], f"tags.published = {name!r}"):
            client.delete_run(old.info.run_id)


def _log_tests(client, run_id: str, out: Path, step: int) -> None:
    for key, file in (("test/final_mean", "eval_final.json"), ("test/policy_mean", "eval.json")):
        if (out / file).is_file():
            client.log_metric(run_id, key, json.loads((out / file).read_text())["mean"], step=step)


def store_run(
    src_uri: str,
    run_id: str,
    name: str,
    out: Path,
    store: Path,
    step: int,
    replace: dict[str, list] | None = None,
) -> str:
    """Copy the run's MLflow record into the published store, replacing an earlier copy of
    ``name``; ``replace`` gives some keys' (step, value) histories instead of the record's
    (tagged ``tatd3.histories_from=checkpoint``)."""
    from mlflow.tracking import MlflowClient

    from tatd3.tracking import copy_runs

    run = MlflowClient(tracking_uri=src_uri).get_run(run_id)
    with editing(store) as uri:
        dst = MlflowClient(tracking_uri=uri)
        _unpublish(dst, name)
        tags = {"published": name, "published_group": group_of(name)}
        if replace:
            tags["tatd3.histories_from"] = "checkpoint"
        (copy_id,) = copy_runs(src_uri, uri, [run], {run_id: tags},
                               replace={run_id: replace} if replace else None).values()  # fmt: skip
        _log_tests(dst, copy_id, out, step)
    return copy_id


def import_folder(folder: Path, store: Path, params: dict[str, str], experiment: str) -> str:
    """A results folder published before the store existed, as a run of the store, from what
    the folder holds: params from ``config.yaml`` (else ``summary.json``) and ``params``, the
    episodes and evaluations from its CSVs (the MLflow histories they were exported from),
    the test evaluations. Tagged ``tatd3.imported_from=csv``: its source run is gone."""
    import time

    from mlflow.entities import Metric, Param
    from mlflow.tracking import MlflowClient

    from tatd3.config import flatten

    finished = (folder / SUMMARY).is_file()
    summary = json.loads((folder / (SUMMARY if finished else "progress.json")).read_text())
    values = {
        "env.id": summary["env_id"],
        "agent.n_actors": summary["n_actors"],
        "train.seed": summary["seed"],
    }
    if (folder / CONFIG).is_file():
        values.update(flatten(yaml.safe_load((folder / CONFIG).read_text())))
    values.update(params)
    now = int(time.time() * 1000)
    metrics = []
    episodes = pd.read_csv(folder / "episodes.csv")
    for column, key in (("return", "train/episode_return"), ("length", "train/episode_length"),
                        ("mean100", "train/return_mean100")):  # fmt: skip
        metrics += [Metric(key, float(v), now, int(s)) for s, v in
                    zip(episodes["env_step"], episodes[column], strict=True)]  # fmt: skip
    evals = pd.read_csv(folder / "evals.csv")
    for column in ("mean", "std"):
        metrics += [Metric(f"eval/{column}", float(v), now, int(s)) for s, v in
                    zip(evals["env_step"], evals[column], strict=True)]  # fmt: skip
    name = folder.name
    with editing(store) as uri:
        client = MlflowClient(tracking_uri=uri)
        _unpublish(client, name)
        found = client.get_experiment_by_name(experiment)
        exp_id = found.experiment_id if found else client.create_experiment(experiment)
        tags = {
            "published": name,
            "published_group": group_of(name),
            "tatd3.imported_from": "csv",
            "source_run_id": str(summary["mlflow_run_id"]),
        }
        run_id = client.create_run(exp_id, tags=tags, run_name=name).info.run_id
        items = [Param(k, str(v)) for k, v in values.items()]
        for i in range(0, len(items), 100):
            client.log_batch(run_id, params=items[i : i + 100])
        for i in range(0, len(metrics), 1000):
            client.log_batch(run_id, metrics=metrics[i : i + 1000])
        _log_tests(client, run_id, folder, int(summary["env_steps"]))
        client.set_terminated(run_id, status="FINISHED" if finished else "KILLED")
    return run_id


def _fmt(values: list, digits: int = 0, unit: str = "") -> str:
    got = [v for v in values if v is not None]
    if not got:
        return "not reached"
    text = " / ".join(f"{v:,.{digits}f}{unit}" for v in got)
    missed = len(values) - len(got)
    return text + (f" ({missed} not reached)" if missed else "")


def _eval_episodes(folder: Path, summary: dict) -> int:
    if (folder / CONFIG).is_file():
        return int(yaml.safe_load((folder / CONFIG).read_text())["train"]["eval_episodes"])
    return int(summary.get("eval_episodes", 10))


def table(out_root: Path) -> str:
    """Markdown rows, one per group of published runs (name without ``_s<seed>``)."""
    groups: dict[str, list[Path]] = {}
    for summary in sorted(out_root.glob("*/summary.json")):
        group = group_of(summary.parent.name)
        groups.setdefault(group, []).append(summary.parent)
    lines = [
        "| runs | seeds | episodes to 100-ep training mean 300 | env frames to it "
        "| first eval ≥ 300 at (frames) | eval episodes | final policy, 100-ep eval "
        "| policy.pt, 100-ep eval | frames used | wall time |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    for group, dirs in groups.items():
        s = [json.loads((d / "summary.json").read_text()) for d in dirs]
        finals = [json.loads((d / "eval_final.json").read_text())["mean"] for d in dirs]
        bests = [
            json.loads((d / "eval.json").read_text())["mean"]
            for d in dirs
            if (d / "eval.json").exists()
        ]
        # The periodic evals' episodes: train.eval_episodes in config.yaml, or an SB3 run's
        # summary key (10 where neither says, as SB3 runs before it was recorded).
        protocols = [_eval_episodes(d, x) for d, x in zip(dirs, s, strict=True)]
        first_300 = []
        for d in dirs:
            evals = pd.read_csv(d / "evals.csv")
            hits = evals.loc[evals["mean"] >= SOLVED_THRESHOLD, "env_step"]
            first_300.append(int(hits.iloc[0]) if len(hits) else None)
        lines.append(
            f"| {group} | {len(dirs)} | {_fmt([x['episodes_to_300'] for x in s])} "
            f"| {_fmt([x.get('env_steps_to_300') for x in s])} "
            f"| {_fmt(first_300)} | {' / '.join(sorted(set(map(str, protocols))))} "
            f"| {_fmt(finals, 1)} | {_fmt(bests, 1) if bests else '—'} "
            f"| {_fmt([x['env_steps'] for x in s])} "
            f"| {_fmt([x['wall_s'] / 60 for x in s], 1, ' min')} |"
        )
    return "\n".join(lines)


def published_name(plan_name: str) -> str:
    """What a validation run (``future_work/validate-t57-s1000`` in its plan) is published as:
    ``future_work_validate_t57_s1000``. The one place that says so: the pipeline asks
    ``publish.py validation-runs`` too."""
    return plan_name.replace("/", "_").replace("-", "_")


def validation_runs(where: Path) -> list[tuple[Path, str]]:
    """Each run dir of the validation dir ``where`` that exists, with its published name (from
    the plan's run names, as ``restore_validation`` finds them again)."""
    plan = json.loads((where / PLAN).read_text())
    pairs = zip(plan["dirs"], plan["names"], strict=True)
    return [(where / run, published_name(name)) for run, name in pairs if (where / run).is_dir()]


def restore_validation(plan_path: Path, dest: Path, published: Path) -> list[str]:
    """A new checkout's validation dir from a validation's committed ``validation_plan.json``
    and its runs published so far: each finished run gets back its ``summary.json`` and
    ``validation_test.json``, all that ``tatd3 best validate=true resume=<dest>`` needs of a
    finished run to rank it, and it trains the rest. Returns the names restored."""
    if (dest / PLAN).exists():
        raise SystemExit(f"{dest} already holds a validation; give a new dir")
    plan = json.loads(plan_path.read_text())
    dest.mkdir(parents=True)
    restored = []
    for run, name in zip(plan["dirs"], plan["names"], strict=True):
        folder = published / published_name(name)
        if (folder / SUMMARY).is_file() and (folder / TESTS).is_file():
            (dest / run).mkdir()
            for part in (SUMMARY, TESTS):
                shutil.copy2(folder / part, dest / run / part)
            restored.append(published_name(name))
    shutil.copy2(plan_path, dest / PLAN)  # last: a dir with its plan is a whole one
    return restored


SNAPSHOT = "snapshot.json"  # when, and on which CPU, a run's progress.json was taken


def merge_progress(new_root: Path, old_root: Path, published: Path, at: str, cpu: str) -> list:
    """Make ``new_root`` (a snapshot of the unfinished runs just taken) hold, per run name, the
    further of it and the last snapshot ``old_root``: a checkout that lost ``runs/`` starts its
    runs again, and its first snapshots must not replace further ones. A run of the last
    snapshot that this one lacks is kept; one published as finished (``published/<name>/``
    has its summary) is left out. The runs taken now get ``snapshot.json`` (``at``, ``cpu``).
    Returns one line per run kept from ``old_root``."""
    for path in new_root.glob("*/progress.json"):
        if not (path.parent / SNAPSHOT).exists():
            write_json(path.parent / SNAPSHOT, {"at": at, "cpu": cpu})
    kept = []
    for path in sorted(old_root.glob("*/progress.json")) if old_root.is_dir() else []:
        name = path.parent.name
        if (published / name / SUMMARY).is_file():
            continue
        old_steps = json.loads(path.read_text())["total_steps"]
        now = new_root / name / "progress.json"
        if now.is_file():
            new_steps = json.loads(now.read_text())["total_steps"]
            if new_steps >= old_steps:
                continue
            shutil.rmtree(now.parent)
            why = f"further than this snapshot's {new_steps:,}"
        else:
            why = "not in this snapshot"
        shutil.copytree(path.parent, new_root / name)
        kept.append(f"{name}: the last snapshot's {old_steps:,} steps kept ({why})")
    return kept


def progress_table(out_root: Path) -> str:
    """Markdown rows, one per unfinished published run (its ``progress.json``): where it
    stands at its last checkpoint, and when and where that was (its ``snapshot.json``)."""
    lines = [
        "| run | env | agent steps done / budget | episodes | 100-ep training mean "
        "| positive episodes of the last 100 | last eval (episodes) | best eval "
        "| best.pt, test (episodes) | wall time | snapshot |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for path in sorted(out_root.glob("*/progress.json")):
        p = json.loads(path.read_text())
        stamp = path.parent / SNAPSHOT
        taken = "—"
        if stamp.is_file():
            s = json.loads(stamp.read_text())
            taken = f"{s['at']}, {s['cpu']}"
        config = yaml.safe_load((path.parent / CONFIG).read_text())
        train = config.get("train", {})
        budget = f"{p['total_steps']:,} / {train.get('total_steps', 0):,}"
        if train.get("max_episodes"):
            budget += f" (or {train['max_episodes']} episodes)"
        last = "—"
        if p["evals"]:
            e = p["evals"][-1]
            last = f"{e['mean']:.1f} at {e['env_step']:,} frames ({train.get('eval_episodes')})"
        best = "—" if p["best_eval_mean"] is None else f"{p['best_eval_mean']:.1f}"  # no eval yet
        tested = "—"
        if (path.parent / EVAL_BEST).is_file():
            t = json.loads((path.parent / EVAL_BEST).read_text())
            tested = f"{t['mean']:.1f} ± {t['std']:.1f}, step {t['step']:,} ({t['episodes']})"
        lines.append(
            f"| {path.parent.name} | {p['env_id']} | {budget} | {p['episodes']} "
            f"| {p['return_mean100']:.1f} | {p['positive_episodes_last100']} | {last} "
            f"| {best} | {tested} | {p['wall_s'] / 3600:.1f} h | {taken} |"
        )
    return "\n".join(lines)


def validation_table(csv: Path) -> str:
    """Markdown rows of a ``tatd3 best validate=true`` table (``validation.csv``), one per
    config: its values, the validation score, both policies' 100-episode test medians and IQMs,
    and per seed the episode of a 100-episode training mean of 300 and the frames to the first
    periodic eval of 300 ("—": never)."""
    frame = pd.read_csv(csv, dtype=str)
    keys = [c for c in frame.columns if c.startswith("agent.")]

    def num(value: str | None, digits: int = 1) -> str:
        if value is None or pd.isna(value) or value in ("None", "nan", ""):
            return "—"
        return f"{float(value):,.{digits}f}"

    def per_seed(cell: str, digits: int = 0) -> str:
        return " / ".join(num(v, digits) for v in str(cell).split())

    lines = [
        "| rank | trial | " + " | ".join(f"`{k}`" for k in keys) + " | validation score (95% CI) "
        "| `best.pt` test, median / IQM | final policy test, median / IQM | seeds "
        "| episodes to a training mean of 300 | frames to the first eval ≥ 300 (median) |",
        "|---" * (len(keys) + 8) + "|",
    ]
    for _, r in frame.iterrows():
        values = " | ".join(f"{float(r[k]):.3g}" for k in keys)
        lines.append(
            f"| {r['rank']} | {r['trial']} | {values} "
            f"| {num(r['validate_mean'])} ({num(r['ci_low'])} to {num(r['ci_high'])}) "
            f"| {num(r['test_median'])} / {num(r['test_iqm'])} "
            f"| {num(r.get('test_final_median'))} / {num(r.get('test_final_iqm'))} "
            f"| {r['seeds'].replace(' ', ' / ')} | {per_seed(r['episodes_to_300'])} "
            f"| {per_seed(r['frames_to_eval_300'])} ({num(r['frames_to_eval_300_median'], 0)}) |"
        )
    return "\n".join(lines)


def figures(out_root: Path, groups: list[str], name: str = "learning_curves.png") -> list[Path]:
    """Every published run of ``groups``: eval vs env frames, training mean vs episode, drawn
    into ``out_root/name``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, (ax_eval, ax_train) = plt.subplots(1, 2, figsize=(13, 4.8))
    env_id = "BipedalWalker-v3"  # a run folder with no config.yaml: the paper's normal walker
    for color, group in zip(colors, groups):
        dirs = sorted(d for d in out_root.glob(f"{group}_s*") if (d / "episodes.csv").is_file())
        if dirs and (dirs[0] / CONFIG).is_file():
            env_id = yaml.safe_load((dirs[0] / CONFIG).read_text())["env"]["id"]
        for i, run in enumerate(dirs):
            label = f"{group} ({len(dirs)} seeds)" if i == 0 else None
            evals = pd.read_csv(run / "evals.csv")
            ax_eval.plot(
                evals["env_step"],
                evals["mean"],
                "o-",
                ms=3,
                lw=1.2,
                color=color,
                alpha=0.8,
                label=label,
            )
            episodes = pd.read_csv(run / "episodes.csv")
            ax_train.plot(
                episodes["episode"],
                episodes["mean100"],
                lw=1.5,
                color=color,
                alpha=0.8,
                label=label,
            )
    ax_eval.set(xlabel="environment frames", ylabel="deterministic eval return (10–20 episodes)")
    ax_train.set(xlabel="episode", ylabel="100-episode mean training return")
    m = MILESTONES.get(env_id, MILESTONES["BipedalWalker-v3"])
    ax_train.axvline(m["episode"], color="tab:red", ls=":", lw=1, label=f"paper: {m['claim']}")
    ax_train.axhline(m["score"], color="tab:red", ls=":", lw=1)
    ax_eval.axhline(m["reference"], color="tab:green", ls="--", lw=1, label=m["reference_label"])
    for ax in (ax_eval, ax_train):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    fig.suptitle(f"{env_id} on a 2-core CPU: each line is one seed")
    fig.tight_layout()
    path = out_root / name
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return [path]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    one = sub.add_parser("run", help="publish one finished run dir")
    one.add_argument("run_dir", type=Path)
    one.add_argument("name")
    one.add_argument("--episodes", type=int, default=100)
    one.add_argument("--select-episodes", type=int, default=50)
    one.add_argument(
        "--top", type=int, default=5, help="kept eval policies (by training eval) to validate"
    )
    one.add_argument(
        "--test-best",
        action="store_true",
        help="an unfinished run: copy its best.pt and test it over --episodes (eval_best.json)",
    )
    imp = sub.add_parser(
        "import", help="put results folders published before the store existed into it"
    )
    imp.add_argument("names", nargs="+", help="folders of experiments/results/")
    imp.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a param the folder does not record (e.g. env.action_repeat=3)",
    )
    imp.add_argument("--experiment", default="tatd3")
    sub.add_parser("table", help="print the markdown results table")
    sub.add_parser("progress", help="print a table of the unfinished runs published")
    merge = sub.add_parser(
        "merge-progress",
        help="keep, per run, the further of this snapshot (--results) and the last one",
    )
    merge.add_argument("last", type=Path, help="the last one (experiments/results/in_progress)")
    merge.add_argument("--cpu", required=True, help="this machine's CPU, for snapshot.json")
    merge.add_argument(
        "--published", type=Path, default=RESULTS, help="where finished runs are published"
    )
    restore = sub.add_parser(
        "restore-validation",
        help="a validation dir from a committed validation_plan.json and the runs published",
    )
    restore.add_argument("plan", type=Path, help="e.g. results/future_work/validation_plan.json")
    restore.add_argument("dest", type=Path, help="the new validation dir (validate-<id>)")
    runs = sub.add_parser(
        "validation-runs", help="each run dir of a validation dir, a TAB, its published name"
    )
    runs.add_argument("dir", type=Path, help="a validation dir (validate-<id>)")
    val = sub.add_parser("validation", help="print a validation.csv as a markdown table")
    val.add_argument("csv", type=Path, help="<validation dir>/validation.csv")
    fig = sub.add_parser("figures", help="learning_curves.png of the published runs")
    fig.add_argument("groups", nargs="+", help="run name prefixes, e.g. normal_tatd3")
    fig.add_argument("--name", default="learning_curves.png", help="the figure's file name")
    parser.add_argument("--results", type=Path, default=RESULTS)
    args = parser.parse_args()
    if args.cmd == "run":
        out = publish_run(
            args.run_dir,
            args.name,
            args.episodes,
            args.results,
            select_episodes=args.select_episodes,
            top=args.top,
            test_best=args.test_best,
        )
        print(out)
    elif args.cmd == "import":
        bad = [item for item in args.param if "=" not in item or item.startswith("=")]
        if bad:
            raise SystemExit(f"--param {bad[0]!r} is not KEY=VALUE (e.g. env.action_repeat=3)")
        params = dict(item.partition("=")[::2] for item in args.param)
        for name in args.names:
            folder = args.results / name
            if not (folder / "episodes.csv").is_file():
                raise SystemExit(f"{folder} has no episodes.csv; give a published results folder")
            run_id = import_folder(folder, args.results / STORE, params, args.experiment)
            print(f"{name}: run {run_id} in {args.results / STORE}")
    elif args.cmd == "validation":
        if not args.csv.is_file():
            raise SystemExit(f"{args.csv} is not a file; give a validation dir's validation.csv")
        print(validation_table(args.csv))
    elif args.cmd == "figures":
        print(*figures(args.results, args.groups, args.name), sep="\n")
    elif args.cmd == "progress":
        print(progress_table(args.results))
    elif args.cmd == "restore-validation":
        if not args.plan.is_file():
            raise SystemExit(f"{args.plan} is not a file; give a validation_plan.json")
        names = restore_validation(args.plan, args.dest, args.results)
        print(f"{args.dest}: {len(names)} finished runs restored", *names, sep="\n  ")
    elif args.cmd == "validation-runs":
        if not (args.dir / PLAN).is_file():
            raise SystemExit(f"{args.dir} has no {PLAN}; give a validation dir (validate-<id>)")
        for run, name in validation_runs(args.dir):
            print(f"{run}\t{name}")
    elif args.cmd == "merge-progress":
        at = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
        for line in merge_progress(args.results, args.last, args.published, at, args.cpu):
            print(line)
    else:
        print(table(args.results))


if __name__ == "__main__":
    main()
