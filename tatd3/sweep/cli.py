"""``tatd3 sweep``: the command-line edge of :mod:`tatd3.sweep` (``tatd3 best``:
:mod:`tatd3.sweep.best_cli`)."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from tatd3 import command
from tatd3.errors import UserError
from tatd3.masking import mask_uri
from tatd3.process import default_threads
from tatd3.spawned import check_workers
from tatd3.sweep.checkpoint_store import MLFLOW, check_checkpoint_store
from tatd3.sweep.ray_launcher import check_launcher
from tatd3.sweep.spec_checks import check_sampler_and_pruner, check_space
from tatd3.sweep.study import DEFAULT_STORAGE

SWEEP_KEYS = {
    "n_trials": 20,
    "workers": "auto",
    "population": 1,
    "storage": "",
    "study": "",
    "threads": 0,
    "out": "",
    "checkpoint_store": "",
    "launcher": "local",
    "ray.address": "auto",
}


def cmd_sweep(args: list[str], command_line: str = "tatd3 sweep") -> int:
    """tatd3 sweep <spec.yaml> [n_trials= workers= population= storage= study= threads= out=
    checkpoint_store= launcher=local ray.address=auto] [overrides]

    checkpoint_store= is a folder every worker's machine can write, or mlflow (the study's
    MLflow run keeps them): each trial's latest checkpoint goes there, so that a trial whose
    machine was lost goes on from it on another. launcher=ray runs the workers as tasks on
    the Ray cluster at ray.address= (docs/many-machines.md)."""
    if not args or args[0] in ("-h", "--help") or "=" in args[0]:
        print(cmd_sweep.__doc__)
        specs = sorted(command.SWEEPS_DIR.glob("*.yaml"))
        print("specs:", ", ".join(f"sweeps/{p.name}" for p in specs))
        return 0 if args and args[0] in ("-h", "--help") else 2
    spec, opts, overrides, probe = _checked_sweep(args)
    # Torch comes in here, after the last check of the command line.
    from tatd3.process import bf16_warning, native_bf16
    from tatd3.sweep.study import create_study

    warning = bf16_warning([probe.agent.precision], native_bf16())
    if warning:  # before anything starts: what a bf16 spec costs on this CPU
        print(warning, file=sys.stderr, flush=True)
    ctx = _sweep_context(spec, opts, overrides, probe, command_line)
    study = create_study(ctx)
    if not study.trials:  # a rerun resumes: its points are in the study
        if spec.control:
            study.enqueue_trial(spec.control, user_attrs={"enqueued": True, "control": True})
        for point in spec.enqueue:
            study.enqueue_trial(point, user_attrs={"enqueued": True})
    _describe_study(study, ctx, opts, probe)
    bar, poll = _progress(study, ctx, opts["n_trials"])
    from tatd3.process import interrupt_on_signals

    interrupt_on_signals()  # SIGTERM ends a sweep as Ctrl-C does, with workers=1 too
    status = "FINISHED"
    try:
        if spec.mode == "pbt":
            from tatd3.sweep.pbt import PbtRun

            PbtRun(ctx).run()
        else:
            _run(ctx, opts, probe, poll)
    except KeyboardInterrupt:
        status = "KILLED"
        raise
    except Exception:
        status = "FAILED"
        raise
    finally:
        bar.close()
        _close_sweep(ctx, study, status)
    return 0


def _run(ctx, opts: dict, probe, poll) -> None:
    """The workers: processes here, or tasks on a Ray cluster (``launcher=ray``)."""
    if opts["launcher"] == "local":
        from tatd3.sweep import workers

        workers.run_workers(ctx, opts["n_trials"], opts["workers"], poll)
        return
    import ray

    from tatd3.sweep.ray_launcher import run_ray_workers, task_context

    def requeue(job: str) -> None:  # the trials of tasks killed on a cancel
        from tatd3.sweep.ray_launcher import requeue_trials_of_job
        from tatd3.sweep.study import load_study

        study = load_study(ctx.storage_url, ctx.study_name)
        requeue_trials_of_job(study, job, ctx.tracking_uri)

    try:
        run_ray_workers(task_context(ctx), opts["n_trials"], opts["workers"], poll,
                        cuda=probe.device == "cuda", on_killed=requeue)  # fmt: skip
    finally:
        ray.shutdown()


def _checked_sweep(args: list[str]) -> tuple:
    """The spec, the sweep's options, its train overrides and the config they compose, all
    checked: a bad value fails here, before the storage is opened (a refused sweep leaves no
    optuna.db behind) and before any worker or trial starts."""
    import re

    from tatd3.sweep.spec import load_spec
    from tatd3.sweep.spec_checks import check_population_spec

    spec = load_spec(args[0])
    opts, overrides = command.split_options(args[1:], SWEEP_KEYS, "sweep")
    for key in ("n_trials", "population"):
        if opts[key] < 1:
            raise UserError(f"{key}={opts[key]} is invalid; allowed: an integer >= 1")
    check_population_spec(spec, opts["population"])
    workers = check_workers(opts["workers"])
    if spec.mode == "pbt":
        if workers not in (None, 1):
            raise UserError(f"workers={opts['workers']} is invalid for mode: pbt; allowed: 1")
        opts["population"] = spec.pbt.population
        opts["n_trials"] = spec.pbt.population  # one trial per member
        workers = 1
    opts["layout"], auto = "", workers is None
    if auto:
        workers, opts["layout"] = _auto_workers(opts)  # on a Ray cluster: its CPUs (_on_ray)
    opts["workers"] = workers
    opts["storage"] = opts["storage"] or DEFAULT_STORAGE
    opts["study"] = opts["study"] or spec.study
    if not re.fullmatch(r"[A-Za-z0-9_.\-]+", opts["study"]):
        raise UserError(
            f"study={opts['study']!r} is invalid; allowed: letters, digits, '_', '-', '.'"
        )
    probe = command.load_config([*spec.base_overrides, *overrides])
    check_checkpoint_store(opts["checkpoint_store"], probe.tracking.enabled)
    if spec.mode == "pbt":  # first: a budget below what the PBT has done is the news
        pbt_dir = Path(opts["out"] or "runs/sweeps") / opts["study"] / "pbt"
        _refuse_budget_below_done(pbt_dir, probe)
    check_space(spec, overrides, command.load_config)
    check_sampler_and_pruner(spec)
    if probe.tracking.enabled:
        from tatd3.tracking_uri import check_reachable

        check_reachable(probe.tracking.uri)
        from tatd3.tracking_store import refuse_deleted_experiment

        refuse_deleted_experiment(probe.tracking.uri, opts["study"], "study=<another name>")
    _refuse_changed_spec(opts["storage"], opts["study"], spec, overrides)
    if spec.mode == "pbt" and opts["launcher"] != "local":
        raise UserError(f"launcher={opts['launcher']} is invalid for mode: pbt; allowed: local")
    address = check_launcher(opts, probe)
    if address:
        _on_ray(address, opts, auto)
    return spec, opts, overrides, probe


def _on_ray(address: str, opts: dict, auto: bool) -> None:
    """Connect to the cluster, check that every node can write the checkpoint store and open
    the storage, and (``workers=auto``) size the workers to the cluster's CPUs."""
    import ray

    from tatd3.sweep.ray_launcher import connect, probe_nodes, without_password

    connect(address)
    try:
        store = opts["checkpoint_store"]  # in MLflow: what the nodes reach is checked above
        probe_nodes(None if store == MLFLOW else Path(store), without_password(opts["storage"]))
    except BaseException:
        ray.shutdown()
        raise
    opts["threads"] = opts["threads"] or 1  # a task's CPUs: one thread each unless asked
    if auto:
        cpus = int(ray.cluster_resources().get("CPU", 1))
        opts["workers"] = max(1, min(cpus // opts["threads"], opts["n_trials"]))
        opts["layout"] = f" (workers=auto: {cpus} CPU(s) on the Ray cluster at {address})"


def _store(store: str) -> Path | str | None:
    """``checkpoint_store=``: a folder, ``mlflow`` (the study's MLflow run), or none."""
    if not store:
        return None
    return MLFLOW if store == MLFLOW else Path(store)


def _auto_workers(opts: dict) -> tuple[int, str]:
    """``workers=auto``: a worker a core (or a core's worth of ``threads=``), no more than
    the trials, and what the sweep's first line says of it. One matrix product a core runs
    faster than one split over cores at these sizes (docs/benchmarks.md, "Population
    layouts")."""
    cores = len(os.sched_getaffinity(0))
    workers = max(1, min(cores // (opts["threads"] or 1), opts["n_trials"]))
    return workers, f" (workers=auto: {cores} core(s))"


def _sweep_context(spec, opts: dict, overrides: list[str], probe, command_line: str):
    """What every worker needs to know of the sweep; opens (or reopens) its MLflow parent."""
    from tatd3.sweep.objective import SweepContext

    parent = None
    if probe.tracking.enabled:
        from tatd3.study_tracking import start_study_run

        parent = start_study_run(
            probe.tracking.uri,
            opts["study"],  # one MLflow experiment per study, named after it
            opts["study"],
            spec.path,
            opts["storage"],
            opts["n_trials"],
            command_line,
        )
    return SweepContext(
        spec=spec,
        storage_url=opts["storage"],
        study_name=opts["study"],
        cli_overrides=overrides,
        make_config=command.load_config,
        out_dir=Path(opts["out"] or "runs/sweeps"),
        checkpoint_store=_store(opts["checkpoint_store"]),
        threads=opts["threads"] or default_threads(opts["workers"]),
        parent_run_id=parent,
        tracking_uri=probe.tracking.uri if probe.tracking.enabled else None,
        population=opts["population"],
        command=command_line,
        experiment=opts["study"],
    )


def _describe_study(study, ctx, opts: dict, probe) -> None:
    """The study's spec and metric name in its storage, and one line on stdout (with the
    precision its trials train in here)."""
    from tatd3.agent import resolve_device
    from tatd3.process import precision_note
    from tatd3.sweep import objective
    from tatd3.sweep.spec_checks import spec_summary

    # (A study started before it remembered its command line learns it here.)
    study.set_user_attr("spec", spec_summary(ctx.spec, ctx.cli_overrides))
    study.set_metric_names([objective.metric_name(ctx.spec)])
    print(
        f"tatd3 sweep: {objective.describe(ctx)}; {opts['workers']} worker(s) x "
        f"{ctx.threads} thread(s){opts['layout']}; "
        + precision_note(probe.agent.precision, resolve_device(probe.device).type)
    )


def _progress(study, ctx, n_trials: int):
    """The sweep's progress bar and ``poll()``, which brings it (and the MLflow parent's
    history of the study) up to date."""
    import optuna
    from tqdm import tqdm

    from tatd3.sweep import study as studies

    bar = tqdm(total=n_trials, desc=f"sweep {ctx.study_name}", unit="trial")
    last = {}
    history = None
    if ctx.parent_run_id:
        from tatd3.study_tracking import StudyHistory

        history = StudyHistory(ctx.tracking_uri, ctx.parent_run_id)
    maximize = study.direction == optuna.study.StudyDirection.MAXIMIZE

    def poll() -> None:
        trials = study.get_trials(deepcopy=False)
        if history is not None:
            history.update(trials, maximize)
        counts = studies.count_trials(trials)
        best = studies.best_table(study, 1)
        shown = {
            "pruned": counts["pruned"],
            "failed": counts["failed"],
            "running": counts["running"],
            "best": f"{best[0]['value']:.1f}" if best and best[0]["value"] is not None else "-",
        }
        if shown == last and bar.n == counts["done"]:
            return
        last.update(shown)
        bar.n = min(counts["done"], n_trials)
        bar.set_postfix(shown)

    return bar, poll


def _refuse_changed_spec(storage: str, study_name: str, spec, overrides: list[str]) -> None:
    """A rerun resumes the study: with the spec (and the command line's train overrides) it
    started with, or not at all."""
    import optuna

    from tatd3.masking import sqlite_file
    from tatd3.sweep.spec_checks import spec_changes
    from tatd3.sweep.study import make_storage

    db = sqlite_file(storage)
    if db is not None and not db.is_file():
        # A new storage holds no study yet (and is not made before the last check), but it
        # must be one that can be made: else the sweep would fail after its MLflow run began.
        folder = db.absolute().parent
        if not folder.is_dir() or not os.access(folder, os.W_OK):
            raise UserError(
                f"storage={mask_uri(storage)!r} cannot be created: {folder} is not a folder "
                "this user can write in; allowed: an sqlite path in such a folder, or a "
                "database URL"
            )
        return
    rdb = make_storage(storage)
    names = {s.study_name for s in optuna.get_all_study_summaries(rdb)}
    if study_name not in names:
        return
    stored = optuna.load_study(study_name=study_name, storage=rdb).user_attrs.get("spec", {})
    changes = spec_changes(stored, spec, overrides)
    if changes:
        raise UserError(
            f"sweep spec {spec.path} or its overrides differ from what study {study_name!r} "
            f"started with ({'; '.join(changes)}); allowed: the same spec and overrides "
            "(tracking, threads, device, progress and checkpoint keys may change, and a "
            "PBT's train.total_steps), or a new study=<name>"
        )


def _refuse_budget_below_done(pbt_dir: Path, probe) -> None:
    """A rerun may extend or cut an unfinished PBT's budget (``train.total_steps``), as
    ``tatd3 train resume=`` may, but not below the steps its members have done, and a finished
    PBT's not at all: one line, before the sweep opens its MLflow run."""
    manifest = pbt_dir / "population.json"  # tatd3.run.POPULATION (without torch's import)
    if not manifest.is_file():
        return
    saved = json.loads(manifest.read_text())
    # The most agent steps a member has done (the population's lockstep count where the
    # manifest does not say: a member that waited to be revived has fewer).
    done = max(int(e.get("steps", saved["step"])) for e in saved["members"])
    if probe.train.total_steps < done:
        raise UserError(
            f"train.total_steps={probe.train.total_steps} is below the {done} steps this PBT "
            f"has done ({pbt_dir}); allowed: {done} or more"
        )
    if not all(entry["state"] == "finished" for entry in saved["members"]):
        return
    budget = max(entry["summary"]["total_steps"] for entry in saved["members"])
    if probe.train.total_steps > budget:
        # Its trials are told and its lineage written: a finished PBT is a result, not a run.
        raise UserError(
            f"train.total_steps={probe.train.total_steps}: this PBT finished at {budget} steps "
            f"per member ({pbt_dir}) and is not extended; allowed: {budget}, or a new "
            "study=<name>"
        )


def _close_sweep(ctx, study, status: str) -> None:
    from tatd3.sweep.study import best_table, count_trials

    trials = study.get_trials(deepcopy=False)
    counts = count_trials(trials)
    best = next((r for r in best_table(study, 1) if r["value"] is not None), None)
    if ctx.parent_run_id:
        import optuna

        from tatd3.study_tracking import close_orphan_trial_runs, finish_study_run

        live = {t.number for t in trials if t.state == optuna.trial.TrialState.RUNNING}
        if status != "FINISHED":
            live = set()  # every worker has stopped: nothing is still running
        close_orphan_trial_runs(ctx.tracking_uri, ctx.parent_run_id, live)
        finish_study_run(ctx.tracking_uri, ctx.parent_run_id, status, best, counts)
    summary = ", ".join(f"{k} {v}" for k, v in counts.items() if k != "waiting")
    line = f"tatd3 sweep: study {ctx.study_name!r} {status.lower()}: {summary}"
    if best:
        line += f"; best trial {best['trial']}: {best['value']:.2f} {json.dumps(best['params'])}"
    print(line)
    from tatd3.ui import look_hint

    experiment = ctx.experiment if ctx.tracking_uri else None  # the study's own
    print(look_hint(ctx.tracking_uri, ctx.storage_url, experiment))
