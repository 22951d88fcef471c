"""A sweep's checkpoint store (``checkpoint_store=``): a folder every worker's machine can
read and write, or ``mlflow``, the study's MLflow artifact store, where each trial's latest
checkpoint and best policy go after every checkpoint, so that a trial whose machine was lost
goes on from there on another machine (:class:`tatd3.sweep.population.TrialSlots` reads its
run dir first, then the store).

In MLflow the files are artifacts of the study's own run (its parent run), under
``checkpoint_store/<study>/trial_<n>/seed_<s>/``: each file in two slots taken in turn
(``latest.pt.a``, ``latest.pt.b``) and a pointer written after its slot (``latest.pt.json``:
the slot and its SHA-256). An upload cut short by a lost machine leaves the pointer
on the other, whole slot; a reader takes a slot only when its hash matches."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from tatd3.errors import UserError

MLFLOW = "mlflow"
ARTIFACTS = "checkpoint_store"  # the folder of the study run's artifacts that holds them


def check_checkpoint_store(store: str, tracking: bool = True) -> None:
    """``checkpoint_store=``: a folder every worker can write (one mount on every machine),
    which must exist: the sweep creates nothing there before it starts; or ``mlflow``, with
    tracking on."""
    if not store:
        return
    if store == MLFLOW:
        if not tracking:
            raise UserError(
                "checkpoint_store=mlflow needs tracking.enabled=true (the study's MLflow run "
                "keeps the checkpoints); allowed without it: a shared folder"
            )
        return
    path = Path(store)
    if not path.is_dir() or not os.access(path, os.W_OK | os.X_OK):
        raise UserError(
            f"checkpoint_store={store!r} is not a folder this process can write; allowed: an "
            "existing folder that every worker can write (a mount shared by their machines)"
        )


def store_path(store: Path, study: str, number: int, seed: int, name: str) -> Path:
    """Where a checkpoint store keeps trial ``number``'s seed ``seed``'s file ``name``."""
    return store / study / f"trial_{number:04d}" / f"seed_{seed}" / name


def copy_to_store(ctx, members: list) -> None:
    """Each saved member's latest checkpoint and best policy into ``ctx.checkpoint_store``:
    in a folder, each by a copy and a rename there (a reader never sees half a file); in
    MLflow, each in its next slot and then its pointer."""
    for m in members:
        # A trial member's run dir is <out>/<study>/trial_<n>/seed_<s>: the store's layout.
        if ctx.checkpoint_store == MLFLOW:
            _upload(ctx, m.run_dir.relative_to(ctx.out_dir), [m.paths.latest, m.paths.best])
            continue
        folder = ctx.checkpoint_store / m.run_dir.relative_to(ctx.out_dir)
        for src in (m.paths.latest, m.paths.best):
            if not src.is_file():
                continue
            dst = folder / src.name
            dst.parent.mkdir(parents=True, exist_ok=True)
            part = dst.with_name(f".{dst.name}.{os.getpid()}.part")
            shutil.copyfile(src, part)
            os.replace(part, dst)


_slots: dict[str, str] = {}  # artifact folder/name -> the slot written last (this process)


def _upload(ctx, rel: Path, files: list[Path]) -> None:
    import hashlib
    import json
    import tempfile

    from tatd3.tracking_store import mlflow_client

    client = mlflow_client(ctx.tracking_uri)
    where = f"{ARTIFACTS}/{rel.as_posix()}"
    for src in files:
        if not src.is_file():
            continue
        key = f"{where}/{src.name}"
        slot = "b" if _slots.get(key) == "a" else "a"
        with tempfile.TemporaryDirectory(prefix="tatd3-store-") as tmp:
            part = Path(tmp) / f"{src.name}.{slot}"
            shutil.copyfile(src, part)  # what is uploaded is what is hashed
            data = part.read_bytes()
            client.log_artifact(ctx.parent_run_id, str(part), where)
            pointer = Path(tmp) / f"{src.name}.json"
            digest = hashlib.sha256(data).hexdigest()
            pointer.write_text(json.dumps({"slot": slot, "sha256": digest}))
            client.log_artifact(ctx.parent_run_id, str(pointer), where)
        _slots[key] = slot


def fetch_from_mlflow(ctx, number: int, seed: int, name: str) -> Path | None:
    """Trial ``number``'s seed ``seed``'s file ``name`` from the study run's artifacts, checked
    against its pointer's hash, in a local copy under ``<out>/.checkpoint_store/``; None where
    the store has no whole copy of it."""
    import hashlib
    import json

    from tatd3.tracking_store import mlflow_client

    client = mlflow_client(ctx.tracking_uri)
    rel = f"{ctx.study_name}/trial_{number:04d}/seed_{seed}"
    local = ctx.out_dir / ".checkpoint_store" / rel
    local.mkdir(parents=True, exist_ok=True)
    try:
        got = client.download_artifacts(ctx.parent_run_id, f"{ARTIFACTS}/{rel}/{name}.json",
                                        str(local))  # fmt: skip
        pointer = json.loads(Path(got).read_text())
        got = client.download_artifacts(
            ctx.parent_run_id, f"{ARTIFACTS}/{rel}/{name}.{pointer['slot']}", str(local)
        )
    except Exception:  # not stored (MLflow says so in its own words), or a torn pointer
        return None
    data = Path(got).read_bytes()
    if hashlib.sha256(data).hexdigest() != pointer["sha256"]:
        return None
    dst = local / name
    os.replace(got, dst)
    return dst
