"""Shared fixtures: the real Hydra config, shrunk to test budgets."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import torch

from tatd3 import notices
from tatd3.command import load_config
from tatd3.config import register_configs
from tatd3.ui import free_port  # noqa: F401 - the tests' free port, as tatd3 ui picks one

# The library's notices (tatd3.notices) shown as the console script shows them, on the
# stream a test captures, whether or not a command has run in this process yet.
notices.show_on_console()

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
    "train.workers=1",  # a population in the test's process (tests/test_train_split.py splits)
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
    "train.workers=1",
    "tracking.video=false",
]


# Longest first: the two workers take tests in this order (--dist loadgroup), so the suite
# ends on short tests rather than on one worker's 80 s integration test while the other
# waits. The analysis store (one worker builds it and runs its group) goes first of all.
SLOW_FIRST = ["test_analysis.py", "test_ray.py", "test_compare.py", "test_sweep.py",
              "test_tracking.py", "test_faults.py", "test_publish.py", "test_population.py",
              "test_train.py", "test_bench.py", "test_cli.py"]  # fmt: skip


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
    """Poll until ``path`` exists (a run reaching its first evaluation, say); fail the test
    if it has not within ``timeout`` seconds."""
    deadline = time.time() + timeout
    while not path.exists():
        if time.time() >= deadline:
            pytest.fail(f"{path} did not appear within {timeout:.0f} s")
        time.sleep(0.2)


_ONE_THREAD = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _one_thread_env(env: dict | None = None) -> dict:
    return {**os.environ, **_ONE_THREAD, **(env or {})}


def run_cli(
    *args: str, cwd: Path, timeout: float = 300, env: dict | None = None, process: bool = False
):
    """Run ``tatd3`` with one torch thread: as ``tatd3.cli.main`` in this process (see
    :func:`in_process`), or with ``process`` in a subprocess (what a test of the process
    itself needs: its exit on a signal, what its children print to the terminal, its
    imports). ``timeout`` bounds the subprocess only."""
    if not process:
        return in_process(*args, cwd=cwd, env={**_ONE_THREAD, **(env or {})})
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


def in_process(*args: str, cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    """``tatd3 <args>`` as ``tatd3.cli.main`` in this process (what the console script exits
    with), its stdout and stderr captured: a new process costs 3 to 7 s of a core before it
    reads its arguments (torch, then MLflow), and the suite runs about a hundred commands.
    What a command sets for its process is put back after it: the environment, the signal
    handlers, the working directory, torch's threads and tatd3's stop requests."""
    import io

    from tatd3 import process
    from tatd3.cli import main

    out, err = io.StringIO(), io.StringIO()
    saved = dict(os.environ)
    threads = torch.get_num_threads()
    _forget_mlflow_stores()  # what the test itself opened, in its own folder
    try:
        os.environ.update(env or {})
        with (
            kept_signal_handlers(),
            contextlib.chdir(cwd),
            contextlib.redirect_stdout(out),
            contextlib.redirect_stderr(err),
        ):
            try:
                rc = main(list(args))
            except SystemExit as exc:  # what the console script would exit with
                rc = exc.code if isinstance(exc.code, int) else 1
    finally:
        os.environ.clear()
        os.environ.update(saved)
        torch.set_num_threads(threads)
        process._stop_requests.clear()
        _forget_mlflow_stores()
    return subprocess.CompletedProcess(["tatd3", *args], rc, out.getvalue(), err.getvalue())


def _forget_mlflow_stores() -> None:
    """MLflow keeps a store, and its database engine, per URI string for the life of the
    process: after a command run in one test's folder, a relative ``sqlite:///mlflow.db``
    would still open that folder's file. A new process starts with none, so must the next
    command here. Nothing where MLflow was never imported."""
    if "mlflow.tracking" not in sys.modules:
        return
    from mlflow.store.model_registry.sqlalchemy_store import SqlAlchemyStore as RegistryStore
    from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore
    from mlflow.tracking._model_registry.registry import ModelRegistryStoreRegistry
    from mlflow.tracking._tracking_service import utils as tracking_utils
    from mlflow.tracking._tracking_service.registry import TrackingStoreRegistry

    for store in (SqlAlchemyStore, RegistryStore):
        with store._engine_map_lock:
            for engine in store._engine_map.values():
                engine.dispose()
            store._engine_map.clear()
    TrackingStoreRegistry._get_store_with_resolved_uri.cache_clear()
    ModelRegistryStoreRegistry._get_store_with_resolved_uri.cache_clear()
    tracking_utils._tracking_uri = None  # what mlflow.set_tracking_uri set


def refused(*args: str, cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    """``tatd3`` on input it must refuse before doing any work (:func:`in_process`)."""
    return in_process(*args, cwd=cwd, env=env)


def start_cli(
    *args: str, cwd: Path, output: bool = False, env: dict | None = None
) -> subprocess.Popen:
    """Start ``tatd3`` in the background (to kill it); ``output`` pipes stdout and stderr."""
    stream = subprocess.PIPE if output else subprocess.DEVNULL
    return subprocess.Popen(
        [*TATD3, *args], cwd=cwd, stdout=stream, stderr=stream, text=True,
        env=_one_thread_env(env),
    )  # fmt: skip


# --------------------------------------------------------------------------- services
def trials(storage: str, study: str = "t"):
    """The trials of ``study`` in ``storage``."""
    import optuna

    return optuna.load_study(study_name=study, storage=storage).get_trials()


def _pg_bin(name: str) -> str:
    found = shutil.which(name)
    if found:
        return found
    for cand in sorted(Path("/usr/lib/postgresql").glob(f"*/bin/{name}")):
        return str(cand)
    pytest.fail(f"{name} not found: .ci/run installs Debian's postgresql")


PG_PASSWORD = "pgsecret"


@pytest.fixture
def postgres(tmp_path):
    # pytest's tmp dirs are private to root; PostgreSQL runs as the postgres user.
    base = Path(tempfile.mkdtemp(prefix="tatd3-pg-"))
    os.chmod(base, 0o755)
    data = base / "data"
    data.mkdir()
    as_pg = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []
    if as_pg:
        shutil.chown(data, "postgres")
    # A real password, checked (scram-sha-256): a wrong one fails.
    pwfile = base / "pw"
    pwfile.write_text(PG_PASSWORD + "\n")
    if as_pg:
        shutil.chown(pwfile, "postgres")
    subprocess.run(
        [*as_pg, _pg_bin("initdb"), "-D", str(data), "-A", "scram-sha-256", "-U", "postgres",
         f"--pwfile={pwfile}"],
        check=True,
        capture_output=True,
    )  # fmt: skip
    pwfile.unlink()
    for attempt in range(3):  # a free port can be taken by another test's server meanwhile
        port = free_port()
        started = subprocess.run(
            [*as_pg, _pg_bin("pg_ctl"), "-D", str(data), "-l", str(data / "log"), "-w", "-o",
             f"-h 127.0.0.1 -p {port} -k {data}", "start"],
            capture_output=True,
        )  # fmt: skip
        if started.returncode == 0:
            break
        if attempt == 2:
            pytest.fail(f"postgres did not start:\n{(data / 'log').read_text()[-2000:]}")
    subprocess.run(
        [
            *as_pg,
            _pg_bin("createdb"),
            "-h",
            "127.0.0.1",
            "-p",
            str(port),
            "-U",
            "postgres",
            "optuna",
        ],
        check=True,
        capture_output=True,
        env={**os.environ, "PGPASSWORD": PG_PASSWORD},
    )
    yield f"postgresql://postgres:{PG_PASSWORD}@127.0.0.1:{port}/optuna"
    subprocess.run(
        [*as_pg, _pg_bin("pg_ctl"), "-D", str(data), "-m", "immediate", "stop"], capture_output=True
    )
    shutil.rmtree(base, ignore_errors=True)


class Workers:
    """``tatd3 sweep`` worker processes against one storage, and waits that fail loudly."""

    def __init__(self, tmp_path: Path, args: list[str], storage: str) -> None:
        self.tmp_path, self.args, self.storage = tmp_path, args, storage
        self.procs: list[subprocess.Popen] = []

    def start(self) -> subprocess.Popen:
        proc = subprocess.Popen(
            [*TATD3, "sweep", *self.args],
            cwd=self.tmp_path,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        self.procs.append(proc)
        return proc

    def close(self) -> None:
        """Kill what is still running (a failed test must not leave workers behind)."""
        for proc in self.procs:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()

    def running(self) -> list:
        try:
            return [t for t in trials(self.storage) if t.state.name == "RUNNING"]
        except Exception:  # the study does not exist yet
            return []

    def wait_for(self, condition, what: str) -> None:
        deadline = time.time() + 180
        while time.time() < deadline:
            for w in self.procs:
                if w.poll() is not None:
                    pytest.fail(f"a worker exited early: {w.communicate()[1][-2000:]}")
            if condition():
                return
            time.sleep(0.3)
        pytest.fail(f"timed out waiting for {what}")

    def kill_one_mid_trial(self) -> tuple[subprocess.Popen, str, str]:
        """Start a worker, a second once the first runs a trial, SIGKILL the first once both
        are mid-trial; return the victim and the survivor's stdout and stderr at its end."""
        victim = self.start()
        self.wait_for(self.running, "the first trial")
        survivor = self.start()
        self.wait_for(lambda: self.stopped_mid_trial(victim), "both workers mid-trial")
        os.killpg(victim.pid, signal.SIGKILL)
        victim.wait()
        out, err = survivor.communicate(timeout=400)
        assert survivor.returncode == 0, err
        return victim, out, err

    def stopped_mid_trial(self, victim: subprocess.Popen) -> bool:
        """Freeze ``victim`` and say whether both workers are mid-trial; if not, thaw it.
        Frozen, its trial cannot end between this look and the kill (it did, under load,
        and the test saw no killed trial)."""
        os.killpg(victim.pid, signal.SIGSTOP)
        if self.both_mid_trial(victim):
            return True
        os.killpg(victim.pid, signal.SIGCONT)
        return False

    def both_mid_trial(self, victim: subprocess.Popen) -> bool:
        running = self.running()
        return len({t.user_attrs.get("worker_pid") for t in running}) == 2 and any(
            t.user_attrs.get("worker_pid") == victim.pid and t.intermediate_values for t in running
        )


@pytest.fixture
def pools():
    """Make :class:`Workers`; whatever a test leaves running is killed at its end."""
    made: list[Workers] = []

    def make(*args) -> Workers:
        made.append(Workers(*args))
        return made[-1]

    yield make
    for pool in made:
        pool.close()


ADMIN_PASSWORD = "adm1n-Secret-42"


def start_mlflow_server(tmp_path, port: int = 0, auth: bool = False) -> subprocess.Popen:
    """A real ``mlflow server`` on 127.0.0.1 with its store in tmp_path, once healthy; its
    port is ``proc.port`` (``port=0``: one the OS picks, so no other test can take it first).
    ``auth``: MLflow's basic-auth app, user ``admin`` with ``ADMIN_PASSWORD``.

    Healthy means that *this* process logged that it listens: a health check alone can be
    answered by another test's server that took the same free port (the server binds it seconds
    after ``free_port`` let it go), whose end would then cut this test off mid-way."""
    # MLflow 3's job runner starts 8 huey consumers that take ~0.6 of a core while idle (and
    # ~11 CPU-seconds to start), stolen from the other test worker; no test runs a job.
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    if auth:
        env["MLFLOW_AUTH_ADMIN_PASSWORD"] = ADMIN_PASSWORD
        env["MLFLOW_FLASK_SERVER_SECRET_KEY"] = "tatd3-tests"
    log = tmp_path / f"mlflow-server-{time.monotonic_ns()}.out"  # not a file the run writes
    with open(log, "wb") as sink:
        proc = subprocess.Popen(
            [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1",
             "--port", str(port), "--backend-store-uri", f"sqlite:///{tmp_path / 'server.db'}",
             "--artifacts-destination", str(tmp_path / "server-artifacts"), "--workers", "1",
             *(["--app-name", "basic-auth"] if auth else [])],
            stdout=sink,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env=env,
            cwd=tmp_path,  # basic-auth keeps its users in ./basic_auth.db
        )  # fmt: skip

    import requests

    deadline = time.time() + 90
    while time.time() < deadline and proc.poll() is None:
        bound = re.search(r"Uvicorn running on http://127\.0\.0\.1:(\d+)", log.read_text())
        if bound:
            proc.port = int(bound.group(1))
            try:
                if requests.get(f"http://127.0.0.1:{proc.port}/health", timeout=1).ok:
                    return proc
            except requests.RequestException:
                pass
        time.sleep(0.5)
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    tail = "\n".join(log.read_text().splitlines()[-15:])
    pytest.fail(f"mlflow server did not start (exit {proc.returncode}):\n{tail}")


@pytest.fixture
def mlflow_server(tmp_path):
    proc = start_mlflow_server(tmp_path)
    yield proc.port, proc
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
