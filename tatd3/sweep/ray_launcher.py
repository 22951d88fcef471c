"""``tatd3 sweep ... launcher=ray``: the sweep's workers as Ray tasks on a cluster.

Each task runs the worker loop a local worker runs (:func:`tatd3.sweep.workers.worker_loop`)
against the study's storage and MLflow server, which every node reaches over the network;
so the storage is a database server, never an sqlite file. A trial's latest checkpoint goes
to ``checkpoint_store=`` (a folder every node mounts), so a trial whose node is lost is
failed by a worker that outlives it (its pid gone on the host, or its ``last_seen`` stale),
queued again, and goes on from that checkpoint wherever it is asked next; Ray restarts the
lost task on a node with room.

Secrets stay out of Ray: the storage and tracking URIs go to the tasks without their
passwords (each node's environment supplies them: ``PGPASSWORD`` or ``~/.pgpass``,
``MLFLOW_TRACKING_PASSWORD``), the job's entrypoint Ray records is the masked command line,
and what a task prints is masked before Ray's log files see it.
"""

from __future__ import annotations

import contextlib
import os
import socket
from pathlib import Path

from tatd3.errors import UserError
from tatd3.masking import mask_text, mask_uri, sqlite_file

LAUNCHERS = ("local", "ray")
# A task's run dirs: under the sweep's out= on its node, or $TATD3_RUNS_DIR where a node
# sets it (a local disk; the checkpoint store is the shared one).
RUNS_DIR_ENV = "TATD3_RUNS_DIR"


def check_launcher(opts: dict, probe) -> str | None:
    """The Ray address to run on (None: ``launcher=local``), after every check that needs no
    cluster: the launcher's name, a storage and a tracking store other machines can reach, a
    checkpoint store, Ray installed, and a head that answers at the address."""
    if not check_launcher_name(opts["launcher"]):
        return None
    storage = opts["storage"]
    if storage.startswith("sqlite:") or sqlite_file(storage) is not None:
        raise UserError(
            f"storage={mask_uri(storage)!r} is an sqlite file, which the other nodes of a Ray "
            "cluster cannot reach; allowed with launcher=ray: a database server "
            "(storage=postgresql://user@host/db)"
        )
    check_remote_tracking(probe)
    if not opts["checkpoint_store"]:
        raise UserError(
            "launcher=ray needs checkpoint_store=<a folder every node can write, or mlflow>: a "
            "trial whose node is lost goes on from its checkpoint there"
        )
    return ray_head(opts["ray.address"])


def check_launcher_name(launcher: str) -> bool:
    """``launcher=``: True for ``ray``, False for ``local``, else one line."""
    if launcher not in LAUNCHERS:
        raise UserError(f"launcher={launcher!r} is invalid; allowed: {', '.join(LAUNCHERS)}")
    return launcher == "ray"


def check_remote_tracking(probe) -> None:
    """A tracking store that every node of a cluster reaches (or none), or one line."""
    uri = probe.tracking.uri
    if probe.tracking.enabled and not uri.startswith(("http://", "https://", "postgresql")):
        raise UserError(
            f"tracking.uri={mask_uri(uri)!r} is a local store, which the other nodes cannot "
            "reach; allowed with launcher=ray: an MLflow server (tracking.uri=http://host:5000)"
            ", a database, or tracking.enabled=false"
        )


def ray_head(address: str) -> str:
    """``host:port`` of the Ray head at ``address``, with Ray installed, or one line."""
    try:
        import ray  # noqa: F401
    except ImportError:
        raise UserError("launcher=ray needs Ray: pip install 'tatd3[ray]'") from None
    return _answering(address)


def _answering(address: str) -> str:
    """``host:port`` of a Ray head that accepts a connection (``auto``: ``$RAY_ADDRESS``, or
    the cluster this machine started last), or one line."""
    given = address
    if address == "auto":
        address = os.environ.get("RAY_ADDRESS", "")
        from ray._common.utils import get_ray_address_file

        latest = Path(get_ray_address_file(None))  # where `ray start` writes it
        if not address and latest.is_file():
            address = latest.read_text().strip()
        if not address:
            raise UserError(
                "ray.address=auto found no Ray cluster on this machine; start one (ray start "
                "--head) or give ray.address=<host:port>"
            )
    host, _, port = address.removeprefix("ray://").rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except (OSError, ValueError):
        raise UserError(
            f"ray.address={given} ({address}) does not answer; allowed: the host:port of a "
            "running Ray head (ray start --head prints it), or auto"
        ) from None
    return address


def without_password(uri: str) -> str:
    """``uri`` with no password in it, in its user part or a ``password=`` query (the node's
    environment supplies one)."""
    import re

    uri = re.sub(r"([?&])password=[^&]*&?", r"\1", uri).rstrip("?&")
    if "://" not in uri or "@" not in uri.split("://", 1)[1].split("/", 1)[0]:
        return uri
    scheme, rest = uri.split("://", 1)
    netloc, slash, path = rest.partition("/")
    userinfo, _, hostport = netloc.rpartition("@")
    user = userinfo.split(":", 1)[0]
    return f"{scheme}://{user + '@' if user else ''}{hostport}{slash}{path}"


def overrides_without_passwords(overrides: list[str]) -> list[str]:
    """Each override that holds a URI, without its password (:func:`without_password`)."""
    return [without_password(o) if "://" in o else o for o in overrides]


@contextlib.contextmanager
def _masked_entrypoint():
    """Ray records the driver's command line (read from /proc, not ``sys.argv``) as the job's
    entrypoint, shown by ``ray list jobs`` and its dashboard: the masked one instead. Ray has
    no public setting for it, so its reader is replaced while this process connects."""
    import ray._private.utils as ray_utils

    kept = ray_utils.get_entrypoint_name
    masked = mask_text(kept())
    ray_utils.get_entrypoint_name = lambda: masked
    try:
        yield
    finally:
        ray_utils.get_entrypoint_name = kept


def connect(address: str) -> None:
    import ray

    with _masked_entrypoint():
        ray.init(address=address, namespace="tatd3", logging_level="WARNING",
                 log_to_driver=True)  # fmt: skip


def task_context(ctx):
    """What the tasks get of the sweep: its context with no password in a URI."""
    import dataclasses

    overrides = overrides_without_passwords(ctx.cli_overrides)
    tracking = without_password(ctx.tracking_uri) if ctx.tracking_uri else None
    return dataclasses.replace(ctx, storage_url=without_password(ctx.storage_url),
                               tracking_uri=tracking, cli_overrides=overrides)  # fmt: skip


def probe_nodes(store: Path | None, storage: str | None, key: str = "checkpoint_store") -> None:
    """On every live node, a task that writes and removes a file in the folder ``store``
    (given as ``key=``) and opens the storage as the workers will (no password sent): one line
    naming the node where either fails. It makes nothing (no study, no table, no file left)."""
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    probe = ray.remote(num_cpus=0, max_retries=0)(_probe)
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    refs = [
        probe.options(
            scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)
        ).remote(str(store) if store else None, storage, key)
        for n in nodes
    ]
    for node, problem in zip(nodes, ray.get(refs, timeout=300), strict=True):
        if problem:
            raise UserError(f"on Ray node {node['NodeManagerAddress']} ({node['NodeID'][:8]}): "
                            f"{problem}")  # fmt: skip


def _probe(store: str | None, storage: str | None, key: str) -> str:
    import uuid

    try:
        if store is not None:
            path = Path(store) / f".tatd3-probe-{uuid.uuid4().hex}"
            path.write_text("")
            path.unlink()
    except OSError as exc:
        return (f"{key}={store!r} cannot be written there ({exc.strerror}); allowed:"
                " a folder every node mounts and can write")  # fmt: skip
    if storage is None:
        return ""
    try:
        import sqlalchemy

        sqlalchemy.create_engine(storage).connect().close()
    except Exception as exc:  # what the database said, masked, on one line
        said = mask_uri(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
        return (
            f"storage={mask_uri(storage)!r} cannot be opened there ({said}); passwords do "
            "not travel to Ray tasks: start each node with PGPASSWORD set, or a ~/.pgpass"
        )
    return ""


# Seconds a cancelled task has to queue its trials again itself before it is killed.
CANCEL_GRACE = 15.0


def run_ray_workers(ctx, n_trials: int, workers: int, on_poll, cuda: bool, on_killed) -> None:
    """``workers`` tasks of ``ctx.threads`` CPUs (and a GPU each with ``cuda``) until the
    study has ``n_trials`` finished trials. Ctrl-C or SIGTERM cancels them: each is asked to
    stop (a KeyboardInterrupt in it: it queues its trials again), and one still running after
    ``CANCEL_GRACE`` seconds is killed, and ``on_killed(job)`` queues again the trials that
    this Ray job's tasks left RUNNING; a rerun continues them."""
    import ray

    task = ray.remote(num_cpus=ctx.threads, num_gpus=1 if cuda else 0, max_retries=3)(_task)
    refs = [task.options(name=f"tatd3-sweep-{ctx.study_name}-{i}").remote(ctx, n_trials, i)
            for i in range(workers)]  # fmt: skip
    try:
        lost = wait_for(refs, "sweep", on_poll, on_killed)
    finally:
        on_poll()
    if lost and len(lost) == len(refs):
        raise RuntimeError(f"every sweep task was lost ({', '.join(lost)})")


def wait_for(refs: list, what: str, on_poll=None, on_killed=None) -> list[str]:
    """Wait until the Ray tasks ``refs`` have ended (``on_poll()`` every 2 s); the errors of
    those lost with their node once their retries were spent. A task that failed raises (its
    error masked). Ctrl-C or SIGTERM cancels them (:func:`cancel`); where that killed a task,
    ``on_killed(job)`` is called with this Ray job's id."""
    import ray

    pending, lost = list(refs), []
    try:
        while pending:
            if on_poll is not None:
                on_poll()
            done, pending = ray.wait(pending, timeout=2.0)
            for ref in done:
                try:
                    ray.get(ref)
                except ray.exceptions.RayTaskError as exc:
                    raise RuntimeError(f"a {what} task failed: {mask_uri(str(exc))}") from None
                except ray.exceptions.RayError as exc:  # its node or worker lost, retries spent
                    lost.append(type(exc).__name__)
    except KeyboardInterrupt:
        if cancel(pending) and on_killed is not None:
            on_killed(ray.get_runtime_context().get_job_id())
        raise
    return lost


def cancel(refs: list) -> bool:
    """Cancel the tasks ``refs``: a KeyboardInterrupt in each (Ray's cancel), then, for any
    still running after :data:`CANCEL_GRACE` seconds (the interrupt does not always reach a
    task's training), a kill. True where a task was killed."""
    import ray

    for ref in refs:
        ray.cancel(ref)
    if not refs:
        return False
    _, left = ray.wait(refs, num_returns=len(refs), timeout=CANCEL_GRACE)
    for ref in left:
        ray.cancel(ref, force=True)
    if left:
        from tatd3 import notices

        notices.warn(f"tatd3: {len(left)} Ray task(s) still running {CANCEL_GRACE:.0f} s "
                       "after the cancel: killed, and their trials queued again")  # fmt: skip
        ray.wait(left, num_returns=len(left), timeout=60)
    return bool(left)


def requeue_trials_of_job(study, job: str, tracking_uri: str | None) -> list[int]:
    """Fail and queue again each RUNNING trial of the Ray job ``job`` (a sweep whose tasks
    were killed: nobody else will before they look stale); their MLflow runs closed."""
    import optuna

    from tatd3.sweep.population import fail_dead_trial

    running = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,))
    mine = [t for t in running if t.user_attrs.get("ray_job") == job]
    return [t.number for t in mine if fail_dead_trial(study, t, tracking_uri)]


def _task(ctx, n_trials: int, worker: int) -> str:
    """A Ray task's main: today's worker loop, its output masked; returns its node's id."""
    import dataclasses

    import optuna
    import ray

    from tatd3.config import register_configs
    from tatd3.masking import masked_console
    from tatd3.process import limit_threads
    from tatd3.sweep.workers import worker_loop

    context = ray.get_runtime_context()
    node, runs = context.get_node_id(), os.environ.get(RUNS_DIR_ENV)
    ctx = dataclasses.replace(ctx, node=node, ray_job=context.get_job_id(),
                              out_dir=Path(runs) if runs else ctx.out_dir)  # fmt: skip
    limit_threads(ctx.threads)
    register_configs()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    with masked_console():
        worker_loop(ctx, n_trials, worker)
    return node
