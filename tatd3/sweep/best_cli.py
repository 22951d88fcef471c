"""``tatd3 best``: a study's best trials, their export, and their validation on fresh seeds."""

from __future__ import annotations

from pathlib import Path

from tatd3 import command
from tatd3.errors import UserError
from tatd3.masking import mask_uri
from tatd3.sweep.study import DEFAULT_STORAGE

RUNS = "runs/sweeps"  # where a validation trains: runs/sweeps/<study>/validate-<id>

BEST_KEYS = {
    "study": "",
    "storage": "",
    "top": 5,
    "out": "",
    "validate": False,
    "seeds": 3,
    "test_episodes": 0,
    "resume": "",
    "chunk": 0,
    "control": "",
    "launcher": "local",
    "ray.address": "auto",
}


def cmd_best(args: list[str], command_line: str = "tatd3 best") -> int:
    """tatd3 best study=<name> [storage= top=5 out=] [validate=true seeds=3 test_episodes=0
    chunk=0 control=<experiment or "key=value ..."> launcher=local ray.address=auto +
    overrides] [validate=true resume=<validation dir> chunk=0]

    out= is the exported file (a .yaml path) or the folder for <study>.yaml; by default
    conf/experiment/best/ here, where +experiment=best/<study> finds it.

    control= trains a control on the same fresh seeds (an experiment such as
    paper_normal_untuned, or overrides of the study's protocol) and gives each config's paired
    difference from it on the study's objective: 95% t interval, paired t-test p-value.

    chunk=N trains at most N of the validation's runs now (the cheapest first) and says how
    to go on; each later resume= trains the next N, and the last writes validation.csv.

    launcher=ray trains the validation's population as a task on the Ray cluster at
    ray.address= (auto: $RAY_ADDRESS, or the one this machine started), in runs/sweeps/
    here, which every node mounts at the same path."""
    if any(a in ("-h", "--help") for a in args):
        print(cmd_best.__doc__)
        return 0
    opts, overrides = _checked_best(args)
    from tatd3 import compare_ray

    where = {"launcher": opts["launcher"], "ray.address": opts["ray.address"], "out": RUNS}
    with compare_ray.cluster(where, lambda: command.load_config(overrides)) as on:
        return _best(opts, overrides, command_line, on, Path(where["out"]))


def _best(opts: dict, overrides: list[str], command_line: str, cluster, runs: Path) -> int:
    """The table, the export, and the validation (here, or on ``cluster`` in ``runs``)."""
    from tatd3.sweep.study import best_table, load_study

    storage = opts["storage"] or DEFAULT_STORAGE
    study = load_study(storage, opts["study"])
    rows = best_table(study, opts["top"])
    if not any(r["value"] is not None for r in rows):
        pruned = sum(r["state"] == "PRUNED" for r in best_table(study, len(study.trials)))
        raise UserError(
            f"study={opts['study']!r} has no COMPLETE trial to rank or export yet"
            + (f" ({pruned} pruned: a pruned trial's value is an early rung's)" if pruned else "")
        )
    # Torch comes in here (export and validation train), after the last refusal.
    from tatd3.sweep.export import export_best

    # By default under the working directory (conf/experiment/best/), which every verb searches.
    out = _export_path(opts["out"], opts["study"])
    _print_best(study, storage, opts["study"], rows)
    if opts["resume"]:
        # The validation's start exported it; a resume leaves the config tree alone.
        print(f"validation resumes {opts['resume']} (the best config is not exported again)")
    else:
        best = export_best(study, out, storage)
        print(f"best trial {best['trial']} exported to {out}  ({_train_hint(out)})")
    if opts["validate"]:
        _validate(study, opts, overrides, command_line, cluster, runs)
    return 0


def _validate(
    study, opts: dict, overrides: list[str], command_line: str, cluster, runs: Path
) -> None:
    """``validate=true``: the top trials (and the control) on fresh seeds, or the next part."""
    from tatd3.process import interrupt_on_signals
    from tatd3.sweep.export import validate_top

    interrupt_on_signals()  # SIGTERM stops a validation as Ctrl-C does: runs KILLED
    results, where, left = validate_top(
        study,
        opts["top"],
        opts["seeds"],
        command.load_config,
        runs,
        extra_overrides=overrides,
        test_episodes=opts["test_episodes"],
        resume=Path(opts["resume"]) if opts["resume"] else None,
        chunk=opts["chunk"],
        command_line=command_line,
        control=opts["control"] or None,
        cluster=cluster,
    )
    if results is None:
        again = f" chunk={opts['chunk']}" if opts["chunk"] else ""
        runs = f"{left} run{'s' * (left != 1)}"
        print(
            f"\nvalidation: {runs} left in {where}; go on with: tatd3 best "
            f"study={opts['study']} validate=true resume={where}{again}"
        )
        return
    _print_validation(results, where, opts["seeds"])


def _export_path(out: str, study: str) -> Path:
    """Where ``best`` writes the winner: ``out=`` when it names a ``.yaml`` file, else
    ``<study>.yaml`` in the folder it names (by default ``conf/experiment/best/`` here)."""
    if not out:
        path = command.best_dir() / f"{study}.yaml"
    elif Path(out).suffix == ".yaml":
        path = Path(out)
    elif Path(out).exists() and not Path(out).is_dir():
        raise UserError(f"out={out!r} is a file; allowed: a .yaml path or a folder")
    elif Path(out).suffix and not Path(out).is_dir():
        # best.yml would be made a folder: Hydra's +experiment= reads only .yaml files.
        raise UserError(
            f"out={out!r} is not a .yaml path; allowed: a .yaml path or a folder "
            f"(+experiment= reads .yaml files: out={Path(out).with_suffix('.yaml')})"
        )
    else:
        path = Path(out) / f"{study}.yaml"
    command.check_writable("out", out or str(path), path)
    return path


def _train_hint(path: Path) -> str:
    """The command that trains an exported file: ``+experiment=`` finds it only under the
    working directory's ``conf/experiment/``."""
    experiments = Path.cwd() / "conf" / "experiment"
    try:
        name = path.resolve().with_suffix("").relative_to(experiments.resolve()).as_posix()
    except ValueError:
        return (
            "copy it into conf/experiment/best/ to train it: "
            f"tatd3 train +experiment=best/{path.stem}"
        )
    return f"tatd3 train +experiment={name}"


def _checked_best(args: list[str]) -> tuple[dict, list[str]]:
    """``best``'s options and the validation's train overrides, checked before anything is
    exported or trained."""
    opts, overrides = command.split_options(args, BEST_KEYS, "best")
    if not opts["study"]:
        raise UserError("best needs study=<name>")
    for key in ("top", "seeds"):
        if opts[key] < 1:
            raise UserError(f"{key}={opts[key]} is invalid; allowed: an integer >= 1")
    for key in ("test_episodes", "chunk"):
        if opts[key] < 0:
            raise UserError(f"{key}={opts[key]} is invalid; allowed: an integer >= 0")
    if opts["launcher"] != "local" and not opts["validate"]:
        raise UserError(f"launcher={opts['launcher']} needs validate=true (it trains there)")
    if opts["chunk"] and not opts["validate"]:
        raise UserError(f"chunk={opts['chunk']} needs validate=true")
    if opts["control"] and not opts["validate"]:
        raise UserError(f"control={opts['control']!r} needs validate=true")
    if opts["control"] and opts["resume"]:
        raise UserError(
            f"control={opts['control']!r} cannot be given with resume=; the validation goes "
            "on with the control it started with"
        )
    if opts["control"] and "=" not in opts["control"]:
        command.check_experiment("control", opts["control"])
    if opts["resume"]:
        if not opts["validate"]:
            raise UserError(f"resume={opts['resume']!r} needs validate=true")
        fixed = [
            a for a in overrides if not a.startswith(("train.checkpoint_every=", "train.threads="))
        ]
        if fixed:
            raise UserError(
                f"{fixed[0]!r} cannot be given with resume=; the validation goes on with "
                "the settings it started with; allowed: train.checkpoint_every=, train.threads="
            )
        if not Path(opts["resume"]).is_dir():
            raise UserError(
                f"resume={opts['resume']!r} is not a directory; allowed: a validation dir "
                "(runs/sweeps/<study>/validate-<id>)"
            )
    if overrides and not opts["validate"]:
        raise UserError(
            f"unknown argument {overrides[0]!r}; allowed: " + ", ".join(f"{k}=" for k in BEST_KEYS)
        )
    return opts, overrides


def _print_best(study, storage: str, name: str, rows: list[dict]) -> None:
    from tatd3.sweep.objective import format_value

    print(f"study {name!r} ({mask_uri(storage)}), direction {study.direction.name.lower()}")
    print(f"{'trial':>5}  {'value':>10}  {'state':<8}  {'duration':>9}  params")
    # PRUNED trials come after every COMPLETE one, with the rung (step) they stopped at.
    for r in rows:
        value = f"{r['value']:.2f}" if r["value"] is not None else "-"
        state = r["state"]
        if r.get("rung") is not None:  # its value is the report it was pruned on
            state = f"PRUNED at {r['rung']}" + (
                f" ({r['pruned_value']:.2f})" if r["pruned_value"] is not None else ""
            )
        duration = f"{r['duration_s']:.0f}s" if r["duration_s"] is not None else "-"
        params = " ".join(f"{k}={format_value(v)}" for k, v in r["params"].items())
        print(f"{r['trial']:>5}  {value:>10}  {state:<8}  {duration:>9}  {params}")


def _print_validation(results: list[dict], where: Path, seeds: int) -> None:
    per = len(results[0]["seeds"]) if results else seeds
    control = any(r["trial"] == "control" for r in results)
    print(
        f"\nvalidation: top {len(results) - control} trials"
        f"{' and the control' if control else ''} x {per} fresh seeds, ranked by mean"
        f" (runs, validation.csv and validation.md in {where})"
    )
    print(
        f"{'rank':>4}  {'trial':>7}  {'sweep':>9}  {'mean':>9}  {'95% interval':<20}"
        f"  {'final med':>9}  {'final IQM':>9}  {'test IQM':>8}  {'final test':>10}"
        f"  {'ep->300':>7}  {'frames->eval 300':>16}"
        + (f"  {'- control':>9}  {'95% interval':<20}  {'p':>6}" if control else "")
    )

    def show(v, fmt="{:.1f}"):
        return fmt.format(v) if v is not None and v == v else "-"

    for i, r in enumerate(results, 1):
        n = len(r["seeds"])
        reached = r.get("reached_eval_300_seeds", "?")
        solved = f"training mean 300: {r['solved_seeds']}/{n}, eval 300: {reached}/{n}"
        interval = f"[{show(r['ci_low'], '{:.2f}')}, {show(r['ci_high'], '{:.2f}')}]"
        to_300 = show(r["episodes_to_300_median"], "{:.0f}")
        frames = show(r["frames_to_eval_300_median"], "{:.0f}")
        rank = "-" if r["trial"] == "control" else str(i)
        paired = ""
        if control and r["trial"] != "control":
            diff = f"[{show(r['diff_ci_low'], '{:.2f}')}, {show(r['diff_ci_high'], '{:.2f}')}]"
            p_value = show(r["p_value"], "{:.3f}")
            paired = f"  {show(r['diff_mean'], '{:+.2f}'):>9}  {diff:<20}  {p_value:>6}"
        elif control:
            paired = f"  {'':>9}  {'':<20}  {'':>6}"
        print(
            f"{rank:>4}  {r['trial']!s:>7}  {show(r['value'], '{:.2f}'):>9}  "
            f"{r['validate_mean']:>9.2f}  {interval:<20}  {show(r['final_median']):>9}  "
            f"{show(r['final_iqm']):>9}  {show(r['test_iqm']):>8}  "
            f"{show(r['test_final_iqm']):>10}  {to_300:>7}  {frames:>16}{paired}  ({solved})"
        )
    sentences = results[0].get("sentences", []) if results else []
    if sentences:
        print()
        for sentence in sentences:
            print(sentence)
    if control and (where / "compare.md").is_file():
        print(f"\nAs tatd3 compare reads it (compare.md in {where}):")
        print((where / "compare.md").read_text().strip().splitlines()[-1])
