"""Shared fixtures: the real Hydra config, shrunk to test budgets."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from tatd3.command import load_config
from tatd3.config import register_configs

# Tests run two at a time (pytest-xdist) on 2 cores: one torch thread each.
os.environ.setdefault("OMP_NUM_THREADS", "1")
torch.set_num_threads(1)

REPO = Path(__file__).resolve().parent.parent
TATD3 = [sys.executable, "-m", "tatd3.cli"]

# Small networks and budgets: the suite must stay under 15 minutes on 2 cores.
FAST = [
    "env=pendulum",
    "agent.hidden_sizes=[32,32]",
    "agent.batch_size=32",
    "train.total_steps=600",
    "train.learning_starts=100",
    "train.eval_every=300",
    "train.eval_episodes=2",
    "train.checkpoint_every=200",
    "train.threads=1",
    "train.progress=false",
    "tracking.enabled=false",
    "tracking.video=false",  # the final episode's GIF: 80% of a 900-step walker run's time
]

# Smaller still, for sweeps and the analysis store: many short runs.
TINY = [
    "env=pendulum",
    "agent.hidden_sizes=[16,16]",
    "train.total_steps=600",
    "train.learning_starts=100",
    "train.eval_every=200",
    "train.eval_episodes=1",
    "train.checkpoint_every=200",
    "tracking.video=false",
]


# Longest first: the two workers take tests in this order (--dist loadgroup), so the suite
# ends on short tests rather than on one worker's 80 s integration test while the other
# waits. The analysis store (one worker builds it and runs its group) goes first of all.
SLOW_FIRST = ["test_analysis.py", "test_sweep.py", "test_tracking.py", "test_faults.py",
              "test_publish.py", "test_population.py", "test_train.py", "test_bench.py",
              "test_cli.py"]  # fmt: skip


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: file order kept


@pytest.fixture
def make_config():
    """Compose conf/config.yaml with the FAST overrides plus the test's own."""
    register_configs()

    def _make(*overrides: str):
        return load_config([*FAST, *overrides])

    return _make


@pytest.fixture(scope="session")
def _empty_mlflow_store(tmp_path_factory) -> Path:
    from mlflow.tracking import MlflowClient

    path = tmp_path_factory.mktemp("mlflow_template") / "mlflow.db"
    MlflowClient(tracking_uri=f"sqlite:///{path}").search_experiments()
    return path


@pytest.fixture
def mlflow_db(_empty_mlflow_store):
    """``mlflow_db(path)`` puts an empty MLflow sqlite store at ``path`` (returns its URI): a
    copy of one made once per worker by MLflow itself, the file a first run would make. A new
    store runs MLflow's 70 schema migrations, 2-3 s of a core; a test that is not about a store's
    creation starts from this one (test_tracking's first test still creates one)."""

    def put(path: Path) -> str:
        path.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(_empty_mlflow_store, path)
        return f"sqlite:///{path}"

    return put


def wait_for_file(path: Path, timeout: float = 120) -> None:
    """Poll until ``path`` exists (a run reaching its first evaluation, say)."""
    deadline = time.time() + timeout
    while not path.exists() and time.time() < deadline:
        time.sleep(0.2)


def _one_thread_env(env: dict | None = None) -> dict:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", **(env or {})}


def run_cli(*args: str, cwd: Path, timeout: float = 300, env: dict | None = None):
    """Run ``tatd3`` in a subprocess with one torch thread."""
    return subprocess.run(
        [*TATD3, *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=_one_thread_env(env),
    )


@contextlib.contextmanager
def kept_signal_handlers():
    """Restores this process's SIGINT, SIGTERM and SIGUSR1 handlers after a block that sets
    tatd3's (``tatd3.cli.main``, ``interrupt_on_signals``): pytest's own Ctrl-C stays."""
    handled = (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1)
    previous = {s: signal.getsignal(s) for s in handled}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


@pytest.fixture
def signal_handlers():
    """:func:`kept_signal_handlers` around a test."""
    with kept_signal_handlers():
        yield


def refused(*args: str, cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    """``tatd3`` on input it must refuse before doing any work, run as ``tatd3.cli.main`` in
    this process (what the console script exits with): a new process costs 2.4 s of a core
    before it reads its arguments, and the suite checks a few dozen such inputs. Returns what
    :func:`run_cli` does. A few tests keep the whole process (test_cli's exit-code test)."""
    import io

    from tatd3.cli import main

    out, err = io.StringIO(), io.StringIO()
    saved = dict(os.environ)
    try:
        os.environ.update(env or {})
        with (
            kept_signal_handlers(),
            contextlib.chdir(cwd),
            contextlib.redirect_stdout(out),
            contextlib.redirect_stderr(err),
        ):
            rc = main(list(args))
    finally:
        os.environ.clear()
        os.environ.update(saved)
    return subprocess.CompletedProcess(["tatd3", *args], rc, out.getvalue(), err.getvalue())


def start_cli(
    *args: str, cwd: Path, output: bool = False, env: dict | None = None
) -> subprocess.Popen:
    """Start ``tatd3`` in the background (to kill it); ``output`` pipes stdout and stderr."""
    stream = subprocess.PIPE if output else subprocess.DEVNULL
    return subprocess.Popen(
        [*TATD3, *args], cwd=cwd, stdout=stream, stderr=stream, text=True,
        env=_one_thread_env(env),
    )  # fmt: skip
