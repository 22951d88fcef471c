"""Worker processes: asynchronous trials against one storage, signals, and re-queueing.

Nothing is lost: each worker marks its running trials alive, so a trial whose worker died is
failed and re-queued with the same parameters, and continues from its checkpoint
(:mod:`tatd3.sweep.population`); a Ctrl-C or SIGTERM re-queues the interrupted trials; a
rerun of the same command resumes the study.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
from collections.abc import Callable

import optuna

from tatd3 import notices
from tatd3.masking import masked_console
from tatd3.process import interrupt_on_signals, limit_threads
from tatd3.spawned import watch_parent
from tatd3.sweep.objective import SweepContext


def worker_loop(ctx: SweepContext, n_trials: int, worker: int = 0) -> None:
    """Run trials until the study has ``n_trials`` finished ones (earlier runs count), as a
    population of ``ctx.population`` slots (one slot: one trial at a time, its seeds in
    lockstep); then, with ``TATD3_PHASES_DIR`` set, write where this process's time went
    (tatd3.phases)."""
    from tatd3 import phases
    from tatd3.sweep.population import PopulationWorker

    try:
        PopulationWorker(ctx, n_trials, ctx.population, worker).run()
    finally:
        phases.dump()


def _worker_main(ctx: SweepContext, n_trials: int, worker: int, parent: int) -> None:
    from tatd3.config import register_configs

    limit_threads(ctx.threads)
    register_configs()
    interrupt_on_signals(once=True)
    watch_parent(parent)  # a parent SIGKILLed cannot pass it on: the worker ends as on SIGTERM
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    notices.show_on_console()  # a spawned process: the sweep's terminal shows its notices
    with masked_console():
        _worker_body(ctx, n_trials, worker, parent)


def _worker_body(ctx: SweepContext, n_trials: int, worker: int, parent: int) -> None:
    """The worker process's main: what it returns is its exit status (``SystemExit``, as a
    console script's main ends), which its parent reads."""
    try:
        worker_loop(ctx, n_trials, worker)
    except Exception:  # what failed, for the log (masked, as all this process prints)
        import traceback

        sys.stderr.write(traceback.format_exc())
        sys.exit(1)
    except KeyboardInterrupt:
        if os.getppid() != parent and ctx.parent_run_id and ctx.tracking_uri:
            # The parent was killed outright: nobody else will close the study's run.
            from tatd3.study_tracking import close_run

            close_run(ctx.tracking_uri, ctx.parent_run_id, "KILLED")
        sys.exit(130)


def run_workers(
    ctx: SweepContext, n_trials: int, workers: int, on_poll: Callable[[], None]
) -> None:
    """Run ``workers`` asynchronous worker processes (or this process for 1) to completion."""
    if workers == 1:
        _run_here(ctx, n_trials, on_poll)
        return
    spawn = mp.get_context("spawn")
    limit_threads(ctx.threads)  # inherited by the spawned workers through the environment
    procs = [
        spawn.Process(
            target=_worker_main, args=(ctx, n_trials, i, os.getpid()), name=f"tatd3-worker-{i}"
        )
        for i in range(workers)
    ]
    for p in procs:
        p.start()
    forwarded = []

    def on_sigterm(signum, frame) -> None:
        forwarded.append(signum)
        _forward(procs, signal.SIGTERM)

    def on_sigusr1(signum, frame) -> None:
        # Each worker writes a checkpoint at its next chance and stops; its trial is queued
        # again and a rerun goes on from that checkpoint.
        forwarded.append(signum)
        _forward(procs, signal.SIGUSR1)

    previous = signal.signal(signal.SIGTERM, on_sigterm)
    previous_usr1 = signal.signal(signal.SIGUSR1, on_sigusr1)
    try:
        while any(p.is_alive() for p in procs):
            on_poll()
            for p in procs:
                p.join(timeout=2.0 / workers)
    except KeyboardInterrupt:
        if not forwarded:  # each worker gets one signal, not one per path it reached us by
            _forward(procs, signal.SIGINT)
        for p in procs:
            p.join(timeout=120)
        raise
    finally:
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGUSR1, previous_usr1)
    on_poll()
    _raise_for_exits(procs, forwarded)


def _run_here(ctx: SweepContext, n_trials: int, on_poll: Callable[[], None]) -> None:
    """The one worker in this process, ``on_poll`` every 2 s from a thread beside it."""
    import threading

    stop = threading.Event()

    def poll() -> None:
        while not stop.wait(2.0):
            on_poll()

    thread = threading.Thread(target=poll, daemon=True)
    thread.start()
    try:
        limit_threads(ctx.threads)
        worker_loop(ctx, n_trials, 0)
    finally:
        stop.set()
        thread.join()


def _raise_for_exits(procs, forwarded: list) -> None:
    """Workers that failed, or stopped on a signal this process ``forwarded``: raise."""
    bad = [p.exitcode for p in procs if p.exitcode not in (0, None)]
    if bad:
        if any(code == 130 for code in bad):
            if signal.SIGUSR1 in forwarded:
                from tatd3.process import StopAtCheckpoint

                raise StopAtCheckpoint(
                    "stopped at a checkpoint on SIGUSR1 (each worker's trial, queued again)"
                )
            raise KeyboardInterrupt
        raise RuntimeError(f"sweep workers exited with codes {bad}")


def _forward(procs, sig) -> None:
    for p in procs:
        if p.is_alive() and p.pid:
            try:
                os.kill(p.pid, sig)
            except ProcessLookupError:
                pass
    if sig == signal.SIGTERM:
        raise KeyboardInterrupt
