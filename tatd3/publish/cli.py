"""``tatd3 publish``: publish runs into ``experiments/results/``, print its tables, draw its
figures, restore a validation.

    tatd3 publish run runs/normal_tatd3_s0 normal_tatd3_s0     # MLFLOW_TRACKING_URI: its store
    tatd3 publish table
    tatd3 publish validation experiments/results/future_work/validation.csv
    tatd3 publish figures normal_tatd3 normal_td3 normal_sb3_td3

What ``run`` writes is in :mod:`tatd3.publish.runs`.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from tatd3.publish.runs import RESULTS, STORE, PublishError, publish_run
from tatd3.publish.store import import_folder
from tatd3.publish.tables import (
    figures,
    merge_progress,
    progress_table,
    restore_validation,
    table,
    validation_runs,
    validation_table,
)
from tatd3.run import VALIDATION_PLAN as PLAN


def cmd_publish(args: list[str], command_line: str = "tatd3 publish") -> int:
    """The ``tatd3 publish`` verb (``--help`` lists its commands)."""
    main(args)
    return 0


def main(argv: list[str] | None = None) -> None:
    """Parse ``argv`` and run its command; a run that cannot be published is one line, exit 1."""
    from tatd3.masking import masked_console

    args = _parser().parse_args(argv)
    with masked_console():
        try:
            COMMANDS[args.cmd](args)
        except PublishError as exc:
            print(exc, file=sys.stderr)
            raise SystemExit(1) from None


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tatd3 publish", description=__doc__.split("\n\n")[0].replace("``", "")
    )
    sub = parser.add_subparsers(dest="cmd", required=True)
    _add_run_commands(sub)
    _add_validation_commands(sub)
    parser.add_argument("--results", type=Path, default=RESULTS)
    return parser


def _add_run_commands(sub) -> None:
    """The subcommands that publish runs and read what is published."""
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


def _add_validation_commands(sub) -> None:
    """The subcommands of a validation's published runs and figures."""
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


def _run(args) -> None:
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


def _import(args) -> None:
    bad = [item for item in args.param if "=" not in item or item.startswith("=")]
    if bad:
        raise PublishError(f"--param {bad[0]!r} is not KEY=VALUE (e.g. env.action_repeat=3)")
    params = dict(item.partition("=")[::2] for item in args.param)
    for name in args.names:
        folder = args.results / name
        if not (folder / "episodes.csv").is_file():
            raise PublishError(f"{folder} has no episodes.csv; give a published results folder")
        run_id = import_folder(folder, args.results / STORE, params, args.experiment)
        print(f"{name}: run {run_id} in {args.results / STORE}")


def _validation(args) -> None:
    if not args.csv.is_file():
        raise PublishError(f"{args.csv} is not a file; give a validation dir's validation.csv")
    print(validation_table(args.csv))


def _restore_validation(args) -> None:
    if not args.plan.is_file():
        raise PublishError(f"{args.plan} is not a file; give a validation_plan.json")
    names = restore_validation(args.plan, args.dest, args.results)
    print(f"{args.dest}: {len(names)} finished runs restored", *names, sep="\n  ")


def _validation_runs(args) -> None:
    if not (args.dir / PLAN).is_file():
        raise PublishError(f"{args.dir} has no {PLAN}; give a validation dir (validate-<id>)")
    for run, name in validation_runs(args.dir):
        print(f"{run}\t{name}")


def _merge_progress(args) -> None:
    at = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    for line in merge_progress(args.results, args.last, args.published, at, args.cpu):
        print(line)


COMMANDS = {
    "run": _run,
    "import": _import,
    "table": lambda args: print(table(args.results)),
    "progress": lambda args: print(progress_table(args.results)),
    "figures": lambda args: print(*figures(args.results, args.groups, args.name), sep="\n"),
    "validation": _validation,
    "restore-validation": _restore_validation,
    "validation-runs": _validation_runs,
    "merge-progress": _merge_progress,
}


if __name__ == "__main__":
    main(sys.argv[1:])
