"""Jobs in spawned processes, each a core's worth of work, with the parent's signals passed on.

What a parent of such jobs owes them: a signal it gets (SIGTERM from a scheduler, SIGUSR1
before a preemption, Ctrl-C) reaches every job once; a job whose parent dies, even by
SIGKILL, stops as it would on a signal; and the parent says how each job ended.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import threading
import time
from collections.abc import Callable, Sequence

# Every signal a parent of populations gets asks each of them for a checkpoint and a stop.
STOP_AT_CHECKPOINT = {signal.SIGINT: signal.SIGUSR1, signal.SIGTERM: signal.SIGUSR1,
                      signal.SIGUSR1: signal.SIGUSR1}  # fmt: skip


def check_workers(value) -> int | None:
    """``workers=``: a count of processes, or ``auto`` (None: chosen when training starts)."""
    from tatd3.errors import UserError

    text = str(value)
    if text == "auto":
        return None
    if not text.isdigit() or int(text) < 1:
        raise UserError(f"workers={text} is invalid; allowed: an integer >= 1, or auto")
    return int(text)


def watch_parent(parent: int, sig: int = signal.SIGTERM) -> None:
    """Send this process ``sig`` when its parent (pid ``parent``) is gone."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os.kill(os.getpid(), sig)

    threading.Thread(target=watch, name="tatd3-parent-watch", daemon=True).start()


def run_spawned(
    target: Callable,
    jobs: Sequence[tuple],
    names: Sequence[str],
    forward: dict[int, int],
    on_poll: Callable[[], None] | None = None,
) -> tuple[list[int | None], list[int]]:
    """Run ``target(*args, parent_pid)`` for each ``args`` of ``jobs``, each in a spawned
    process, until all have ended. A signal this process gets that is a key of ``forward``
    is sent to every job still running as its value, once however many times it arrives
    (Ctrl-C reaches the jobs from the terminal too: a job must take a second signal calmly).
    ``on_poll`` runs every 2 s meanwhile. Returns the jobs' exit codes and the signals this
    process got, in order. Should waiting fail here, the jobs get SIGTERM's ``forward`` and
    are waited for before the error goes on."""
    spawn = mp.get_context("spawn")
    procs = [
        spawn.Process(target=target, args=(*args, os.getpid()), name=name)
        for args, name in zip(jobs, names, strict=True)
    ]
    for p in procs:
        p.start()
    got: list[int] = []

    def pass_on(signum, frame) -> None:
        got.append(signum)
        if len(got) == 1:
            _send(procs, forward[signum])

    previous = {s: signal.signal(s, pass_on) for s in forward}
    try:
        while any(p.is_alive() for p in procs):
            if on_poll is not None:
                on_poll()
            for p in procs:
                p.join(timeout=2.0 / len(procs))
    except BaseException:  # this process failed while waiting: the jobs stop first
        _send(procs, forward.get(signal.SIGTERM, signal.SIGTERM))
        for p in procs:
            p.join(timeout=300)
        raise
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    if on_poll is not None:
        on_poll()
    return [p.exitcode for p in procs], got


def _send(procs, sig: int) -> None:
    for p in procs:
        if p.is_alive() and p.pid:
            try:
                os.kill(p.pid, sig)
            except ProcessLookupError:
                pass


def population_child(threads: int, parent: int, body: Callable[[], None]) -> None:
    """A spawned population's main around ``body``: its threads, configs, signals (each stops
    it at a checkpoint, as its parent's death does) and masked output. Its exit status says
    how it ended: 130, stopped at a checkpoint; 1, failed, with one line (training diverged)
    or its traceback on stderr."""
    import sys

    from tatd3 import notices
    from tatd3.config import register_configs
    from tatd3.errors import NonFiniteError
    from tatd3.masking import masked_console
    from tatd3.process import limit_threads, stop_at_checkpoint_on_signals

    limit_threads(threads)
    register_configs()
    stop_at_checkpoint_on_signals()
    watch_parent(parent, signal.SIGUSR1)
    notices.show_on_console()
    with masked_console():
        try:
            body()
        except KeyboardInterrupt:
            raise SystemExit(130) from None
        except NonFiniteError as exc:
            sys.stderr.write(f"tatd3: training diverged: {exc}\n")
            raise SystemExit(1) from None
        except Exception:  # what failed, for the log (masked, as all this process prints)
            import traceback

            sys.stderr.write(traceback.format_exc())
            raise SystemExit(1) from None
