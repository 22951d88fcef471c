"""Process-wide settings shared by ``train``, ``sweep`` workers and ``bench``.

Thread limits and signal handling are each written once, here.
"""

from __future__ import annotations

import contextlib
import functools
import os
import signal
import threading
import time

THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def default_threads(share: int = 1) -> int:
    """Threads for a process that gets ``1/share`` of the machine when none are asked for.

    That is the cores divided by ``share``, but never more than ``$OMP_NUM_THREADS`` when
    it is set: a user (or a test runner, or a job scheduler) who capped OpenMP meant it, and
    two processes that each take every core run more than 10x slower than one thread each.
    """
    threads = max(1, (os.cpu_count() or 1) // max(1, share))
    cap = os.environ.get("OMP_NUM_THREADS", "").strip()
    if cap.isdigit() and int(cap) > 0:
        threads = min(threads, int(cap))
    return threads


BF16_FLAGS = ("avx512_bf16", "amx_bf16")


# Overrides what /proc/cpuinfo says: 0 treats bf16 as emulated (``precision=auto`` picks
# fp32, ``bench`` marks its bf16 rows), 1 as native. Lets a test reach the emulated case on
# any CPU, and a user keep ``auto`` at fp32 on a CPU that has the instructions.
NATIVE_BF16_VAR = "TATD3_NATIVE_BF16"


def native_bf16(cpuinfo: str | None = None) -> bool | None:
    """Whether this CPU has bf16 matmul instructions (``avx512_bf16`` or ``amx_bf16`` in
    ``/proc/cpuinfo``'s flags; ``$TATD3_NATIVE_BF16`` of 0 or 1 decides instead); None
    where that cannot be read (not Linux)."""
    forced = os.environ.get(NATIVE_BF16_VAR, "").strip()
    if cpuinfo is None and forced in ("0", "1"):
        return forced == "1"
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo") as f:
                cpuinfo = f.read()
        except OSError:
            return None
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            return any(flag in line.split(":", 1)[-1].split() for flag in BF16_FLAGS)
    return None


def resolve_precision(precision: str, device: str, native: bool | None) -> str:
    """What ``agent.precision=auto`` trains in on ``device`` (``native``: :func:`native_bf16`):
    bf16 on a CPU with bf16 instructions, fp32 elsewhere (where torch emulates bf16, 12x
    slower; and on CUDA, not measured). Measured in the real loop (docs/benchmarks.md): on a
    Zen 4 bf16 was 1.5x to 2.2x fp32 for populations of 1 to 8 and 1.3x for a solo ``tatd3
    train``, on a Zen 5 2.2x for a PBT population of 8: no population size was measured where
    native bf16 lost, so the size does not enter the rule. ``fp32`` and ``bf16`` stand."""
    if precision != "auto":
        return precision
    return "bf16" if device == "cpu" and native else "fp32"


class _RunningClock:
    """Wall seconds with the spans the process was stopped in (SIGSTOP, ``kill -STOP`` to lend
    the cores to something else) left out. A daemon thread wakes every ``period`` seconds; a
    wake-up later than ``slack`` past its time means the whole process was not running then.
    Started on first use."""

    def __init__(
        self, period: float = 0.5, slack: float = 2.0, now=time.perf_counter, sleep=time.sleep
    ) -> None:
        self.period, self.slack = period, slack
        self._now, self._sleep = now, sleep
        self.stopped = 0.0
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    def after_fork(self) -> None:
        self._lock = threading.Lock()
        self._thread = None

    def _watch(self) -> None:
        last = self._now()
        while True:
            self._sleep(self.period)
            now = self._now()
            late = now - last - self.period
            if late > self.slack:
                with self._lock:
                    self.stopped += late
            last = now

    def __call__(self) -> float:
        if self._thread is None:
            with self._lock:
                if self._thread is None:
                    self._thread = threading.Thread(
                        target=self._watch, name="tatd3-running-clock", daemon=True
                    )
                    self._thread.start()
        with self._lock:
            return self._now() - self.stopped


running_clock = _RunningClock()
"""Seconds on a clock that stands still while the process is stopped: ``wall_s``, the
steps/s and the status line's time left use it, so a paused run's figures are its own."""
# A forked child has no watcher thread (and maybe a lock its parent's held): it starts its own.
os.register_at_fork(after_in_child=running_clock.after_fork)


@functools.lru_cache(maxsize=4)
def machine_name(cpuinfo: str | None = None) -> str:
    """The CPU a run trains on, as ``/proc/cpuinfo`` names it (the model name, which is only
    ``AMD EPYC`` on some virtual machines, then its family and model, which tell Zen 3 from
    Zen 4), the cores and the torch version: a run's speed depends on all of them."""
    import platform

    import torch

    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo") as f:
                cpuinfo = f.read()
        except OSError:
            cpuinfo = ""
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
        if not line.strip():  # the first processor's block is enough
            break
    name = fields.get("model name") or platform.processor() or platform.machine() or "unknown"
    if "cpu family" in fields and "model" in fields:
        name += f" (family {fields['cpu family']} model {fields['model']})"
    return f"{name}, {os.cpu_count()} cores, torch {torch.__version__}"


def bf16_warning(precisions, native: bool | None) -> str | None:
    """One line for training in bf16 on a CPU that emulates it, else None."""
    from tatd3.config import BF16

    if not set(BF16) & set(precisions) or native is not False:
        return None
    return (
        "tatd3: warning: agent.precision=bf16 on a CPU without bf16 instructions (no "
        + " or ".join(BF16_FLAGS)
        + " in /proc/cpuinfo): it trains the same, but about 10x slower than agent.precision=fp32"
        " here (tatd3 bench population=1 measures both)"
    )


def precision_note(precision: str, device: str) -> str:
    """What ``agent.precision`` trains in on ``device`` and why, for a command's first line:
    ``precision fp32 (auto: this CPU has no bf16 instructions)``."""
    native = native_bf16()
    ran = resolve_precision(precision, device, native)
    from tatd3.config import BF16

    if precision != "auto":
        note = f"precision {ran}"
        if ran in BF16 and native is False:
            note += " (set: emulated on this CPU, about 10x slower than fp32)"
        return note
    why = {True: "this CPU has bf16 instructions", False: "this CPU has no bf16 instructions",
           None: "bf16 support unknown"}[native]  # fmt: skip
    return f"precision {ran} (auto: {why})" if device == "cpu" else f"precision {ran} (auto)"


def limit_threads(threads: int) -> None:
    """Cap torch/OpenMP/MKL threads of this process and of the processes it spawns.

    Two processes that each use every core run more than 10x slower here than with one
    thread each, so anything that runs beside another process takes its share only.
    """
    for var in THREAD_VARS:
        os.environ[var] = str(threads)
    import torch

    torch.set_num_threads(threads)


# Store calls in progress on the main thread (see ``uninterrupted``) and the signals that
# arrived meanwhile.
_store_calls = [0]
_held_signals: list[int] = []


def raise_interrupt(signum, frame) -> None:
    """A signal handler that turns the signal into ``KeyboardInterrupt``, or holds it until
    the store call in progress on the main thread returns (``uninterrupted``); a second one
    meanwhile (a store that hangs, and a user who presses Ctrl-C again) interrupts at once."""
    if _store_calls[0] and threading.current_thread() is threading.main_thread():
        if not _held_signals:
            _held_signals.append(signum)
            return
        _held_signals.clear()
    raise KeyboardInterrupt(f"signal {signum}")


@contextlib.contextmanager
def uninterrupted():
    """Run one database call (MLflow's or Optuna's store) whole: a SIGINT or SIGTERM that
    arrives meanwhile raises ``KeyboardInterrupt`` when it returns.

    A ``KeyboardInterrupt`` raised in the middle of SQLAlchemy's commit or close can leave
    the connection checked out with its transaction open: on sqlite that holds the file's
    write lock, and every later write of the process (closing the trial's and the study's
    runs as KILLED) waits out the busy timeout and fails. Wrap single calls, never a retry
    loop: Ctrl-C waits for at most one call.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _store_calls[0] += 1
    try:
        yield
    finally:
        _store_calls[0] -= 1
        if not _store_calls[0] and _held_signals:
            signum = _held_signals[0]
            _held_signals.clear()
            raise KeyboardInterrupt(f"signal {signum}")


class UninterruptedCalls:
    """A proxy of ``obj`` whose public method calls each run whole (``uninterrupted``, used
    as a decorator: a new hold per call)."""

    def __init__(self, obj) -> None:
        self._obj = obj

    def __getattr__(self, name: str):
        if name == "_obj":  # not set yet (a copy being made): never recurse
            raise AttributeError(name)
        attr = getattr(self._obj, name)
        if name.startswith("_") or not callable(attr):
            return attr
        return uninterrupted()(attr)

    def __repr__(self) -> str:
        return f"<uninterrupted {type(self._obj).__name__}>"


class StopAtCheckpoint(KeyboardInterrupt):
    """Raised by a run that stopped at a checkpoint it wrote on SIGUSR1 (or, in ``tatd3
    train``, on SIGINT or SIGTERM); it closes as KILLED and resumes from there. ``resume``:
    the command that continues it, where the raiser knows it."""

    def __init__(self, message: str, resume: str | None = None) -> None:
        super().__init__(message)
        self.resume = resume


_stop_requests: list[int] = []
# Whether a training loop that checkpoints on request is running (``checkpointing_loop``).
_loop_running = [0]


def stop_requested() -> bool:
    """Whether this process was asked to checkpoint at the next chance, then stop."""
    return bool(_stop_requests)


def stop_signal() -> str:
    """The name of the first signal that asked for the stop (``SIGINT``), or ``""``."""
    return signal.Signals(_stop_requests[0]).name if _stop_requests else ""


def _request_stop(signum, frame) -> None:
    _stop_requests.append(signum)


def _checkpoint_then_stop(signum, frame) -> None:
    """SIGINT or SIGTERM in ``tatd3 train``: the first one, while the loop runs, asks it for a
    checkpoint and a stop at the end of its step (a second one interrupts at once: a step
    or a store that hangs); outside the loop (set-up, the last writes) it interrupts."""
    if _loop_running[0] and not _stop_requests:
        _stop_requests.append(signum)
        return
    raise_interrupt(signum, frame)


@contextlib.contextmanager
def checkpointing_loop():
    """The span in which a training loop honours :func:`stop_requested` at each step's end."""
    _loop_running[0] += 1
    try:
        yield
    finally:
        _loop_running[0] -= 1


def stop_at_checkpoint_on_signals() -> None:
    """SIGINT, SIGTERM and SIGUSR1 each ask the training loop for a checkpoint and a stop at
    the end of its step, however many arrive: a job of a parent that passes its signals on
    (:mod:`tatd3.spawned`) gets a Ctrl-C from the terminal and again from its parent."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1):
        signal.signal(sig, _request_stop)


def interrupt_on_signals(once: bool = False, checkpoint: bool = False) -> None:
    """SIGINT and SIGTERM both raise ``KeyboardInterrupt``, so runs close as KILLED.

    SIGUSR1 asks a run to write a checkpoint at the end of its current step and then stop,
    as a scheduler's warning before a preemption would (e.g. SLURM's ``--signal=USR1@120``):
    nothing after the last interval checkpoint is lost. With ``checkpoint`` (``tatd3
    train``), SIGINT and SIGTERM do the same while the training loop runs, so Ctrl-C loses
    nothing either; a second one interrupts at once.

    SIGINT gets Python's handler back even when the process inherited it as ignored (a
    shell's background job, a test runner): ``kill -INT`` must still stop a run cleanly.
    With ``once``, only the first signal interrupts: a sweep worker that gets Ctrl-C from the
    terminal and again from its parent must not have its clean-up interrupted.
    """
    signal.signal(signal.SIGUSR1, _request_stop)
    if checkpoint:
        signal.signal(signal.SIGINT, _checkpoint_then_stop)
        signal.signal(signal.SIGTERM, _checkpoint_then_stop)
        return
    if not once:
        signal.signal(signal.SIGINT, raise_interrupt)
        signal.signal(signal.SIGTERM, raise_interrupt)
        return
    seen = []

    def first_only(signum, frame) -> None:
        if not seen:
            seen.append(signum)
            raise_interrupt(signum, frame)

    signal.signal(signal.SIGINT, first_only)
    signal.signal(signal.SIGTERM, first_only)
