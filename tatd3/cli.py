"""``tatd3 <verb> [key=value ...]``: the dispatcher of the console script.

Each verb lives in its own module and is imported only when it runs (``tatd3 train`` need
not load pandas or optuna), and is called as ``verb(args, command_line)``. The verbs share
:mod:`tatd3.command`, never this module.
"""

from __future__ import annotations

import errno
import importlib
import signal
import sys

from tatd3.errors import UserError

USAGE = """\
usage: tatd3 <verb> [key=value ...]     (Hydra override syntax)

verbs:
  train      one training run            tatd3 train agent.n_actors=1 train.seed=3
             multirun                    tatd3 train -m train.seed=1,2,3 agent.n_actors=1,2
             continue a killed run       tatd3 train resume=<run dir>
  evaluate   deterministic evaluation    tatd3 evaluate run=<run dir> episodes=100 [video=true]
  sweep      Optuna search               tatd3 sweep sweeps/future_work.yaml n_trials=20 workers=2
  best       best trials, export config  tatd3 best study=<name> [top=5 out=... validate=true]
  compare    configs against a control   tatd3 compare arms.a=<exp or "k=v"> control=<exp> seeds=10
  report     figures and tables          tatd3 report [out=reports/]
  ui         MLflow and optuna-dashboard tatd3 ui [tracking.uri= storage=]
  bench      throughput vs SB3/SBX TD3   tatd3 bench [--json]
  publish    runs into experiments/results   tatd3 publish run <run dir> <name> | table | ...
  publish-study   a study into experiments/  tatd3 publish-study <study> --storage=<url>
  restore-study   a study from trials.csv    tatd3 restore-study <trials.csv> <spec> --storage=<url>

`tatd3 <verb> --help` lists that verb's keys; `tatd3 train --help` prints the config tree.
"""

VERBS = {
    "train": "tatd3.train_cli:cmd_train",
    "evaluate": "tatd3.train_cli:cmd_evaluate",
    "sweep": "tatd3.sweep.cli:cmd_sweep",
    "best": "tatd3.sweep.best_cli:cmd_best",
    "report": "tatd3.report:cmd_report",
    "bench": "tatd3.bench:cmd_bench",
    "compare": "tatd3.compare:cmd_compare",
    "publish": "tatd3.publish.cli:cmd_publish",
    "publish-study": "tatd3.publish.study:cmd_publish_study",
    "restore-study": "tatd3.publish.restore:cmd_restore_study",
    "ui": "tatd3.ui:cmd_ui",
}


# A disk that fills (or a file-size limit) while a checkpoint, figure or summary is written.
FULL_DISK = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)


def _load_verb(verb: str):
    module, _, name = VERBS[verb].partition(":")
    return getattr(importlib.import_module(module), name)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``tatd3`` console script; all it prints is masked (the console sink:
    a password in a message, a traceback or a library's output)."""
    from tatd3 import notices
    from tatd3.masking import masked_console

    notices.show_on_console()  # what the library tells the user: one line each
    with masked_console():
        return _main(sys.argv[1:] if argv is None else argv)


def _main(argv: list[str]) -> int:
    from tatd3 import command

    if not argv or argv[0] in ("-h", "--help", "help"):
        print(USAGE)
        return 0
    # What the user typed, for the runs' tags and notes: the verbs pass it on (the sinks
    # that record it mask it).
    command_line = " ".join(["tatd3", *argv])
    # A process started in the background by a shell (or a test runner) may inherit an
    # ignored SIGINT; `kill -INT` must still stop a run cleanly.
    from tatd3.process import raise_interrupt

    signal.signal(signal.SIGINT, raise_interrupt)  # held while a store call runs
    verb, rest = argv[0], argv[1:]
    if verb not in VERBS:
        return command.fail(f"unknown verb {verb!r}; allowed: {', '.join(VERBS)}")
    try:
        return _load_verb(verb)(rest, command_line) or 0
    except UserError as exc:
        return command.fail(str(exc))
    except KeyboardInterrupt as exc:
        from tatd3.process import StopAtCheckpoint

        why = "interrupted"
        if isinstance(exc, StopAtCheckpoint):
            resume = f": {exc.resume}" if exc.resume else ""
            why = f"{exc}; it resumes from there{resume}"
        print(f"tatd3: {why}", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug or a broken service: the traceback (masked)
        if isinstance(exc, OSError) and exc.errno in FULL_DISK:
            return command.fail(
                f"could not write {exc.filename or 'a file'!s}: {exc.strerror}; free space (or "
                "raise the file-size limit), then resume the run from its last whole checkpoint "
                "or start it again"
            )
        import traceback

        sys.stderr.write(traceback.format_exc())
        return 1


if __name__ == "__main__":
    sys.exit(main())
