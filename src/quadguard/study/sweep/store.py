"""The durable store of a sweep: a folder that survives being killed at any moment.

Layout of ``DIR``::

    manifest.json              what was asked (the sweep's configuration and its hash),
                               the chunk size, the number of chunks and the columns
    chunks/chunk-00000.parquet one file per finished chunk of runs
    runs.parquet, runs.csv     every run, one row each (written when all chunks exist)
    report.json, report.md     the aggregate (quadguard.study.sweep.report)
    *.png                      the figures

Every file is written to a temporary file in the same folder and renamed into place
(``os.replace`` is atomic on POSIX), so a chunk file either holds a whole chunk or
does not exist: a sweep killed at any moment loses at most the chunks in flight.
Running the same command again finds the chunks present and computes only the
missing ones; a *different* command on the same ``DIR`` is refused, naming what
differs (:meth:`Store.open`).

One writer at a time: :meth:`Store.open` takes ``DIR/.lock`` (``filelock``, an OS
advisory lock) and holds it until :meth:`Store.close`, so a second process on the same
folder is refused at once. The OS drops the lock when its holder dies, so the lock file
a killed sweep leaves behind does not block the resume.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import filelock
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

from quadguard import io
from quadguard.errors import QuadguardError

FORMAT = "quadguard-sweep/1"


class SweepStoreError(QuadguardError):
    """The output folder holds something other than this sweep."""


def _atomic_write(path: Path, write) -> None:
    """Call ``write(tmp_path)``, fsync, then rename to ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_parquet(path: Path, table: pa.Table) -> None:
    _atomic_write(Path(path), lambda tmp: pq.write_table(table, tmp))


def write_csv(path: Path, table: pa.Table) -> None:
    _atomic_write(Path(path), lambda tmp: pacsv.write_csv(table, tmp))


def _describe_difference(old: dict, new: dict) -> str:
    parts = []
    for key in sorted(set(old) | set(new)):
        if old.get(key) != new.get(key):
            parts.append(f"{key}: {json.dumps(old.get(key))} there, {json.dumps(new.get(key))} here")
    return "; ".join(parts)


class Store:
    """A sweep's output folder. Create with :meth:`open`."""

    LOCK_NAME = ".lock"

    def __init__(self, root: Path, manifest: dict[str, Any], lock: filelock.BaseFileLock | None = None):
        self.root = Path(root)
        self.manifest = manifest
        self._lock = lock

    def close(self) -> None:
        """Release the folder's lock (the store stays readable)."""
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @classmethod
    def lock(cls, root: Path) -> filelock.BaseFileLock:
        """Take ``root``'s lock without waiting, or refuse in one line."""
        root = Path(root)
        root.mkdir(parents=True, exist_ok=True)
        lock = filelock.FileLock(str(root / cls.LOCK_NAME), timeout=0)
        try:
            lock.acquire()
        except filelock.Timeout:
            raise SweepStoreError(
                f"{root} is in use by another quadguard sweep (it holds {root / cls.LOCK_NAME}); "
                "wait for that one to finish, or choose another --out folder"
            ) from None
        return lock

    # -- layout ---------------------------------------------------------------------

    @property
    def chunk_dir(self) -> Path:
        return self.root / "chunks"

    @property
    def chunk_size(self) -> int:
        return int(self.manifest["chunk_size"])

    @property
    def n_chunks(self) -> int:
        return int(self.manifest["n_chunks"])

    @property
    def n_runs(self) -> int:
        return int(self.manifest["config"]["n"])

    def chunk_path(self, c: int) -> Path:
        return self.chunk_dir / f"chunk-{c:05d}.parquet"

    def chunk_runs(self, c: int) -> range:
        """The run indices of chunk ``c``."""
        return range(c * self.chunk_size, min((c + 1) * self.chunk_size, self.n_runs))

    # -- opening --------------------------------------------------------------------

    @classmethod
    def open(cls, root: Path, config: dict, config_hash: str, chunk_size: int) -> "Store":
        """Open ``root`` for the sweep ``config``: a new folder gets a manifest; a folder
        of the same sweep is resumed with the chunk size it was started with; a folder
        holding anything else is refused.

        Raises:
            SweepStoreError: ``root`` holds a different sweep, or files that are not a
                sweep's.
        """
        root = Path(root)
        lock = cls.lock(root)
        try:
            return cls._open_locked(root, config, config_hash, chunk_size, lock)
        except BaseException:
            lock.release()
            raise

    @classmethod
    def _open_locked(cls, root: Path, config: dict, config_hash: str, chunk_size: int, lock) -> "Store":
        mpath = root / "manifest.json"
        if mpath.exists():
            try:
                manifest = json.loads(mpath.read_text())
                old_config, old_hash = manifest["config"], manifest["config_hash"]
            except (ValueError, KeyError, TypeError):
                raise SweepStoreError(
                    f"{mpath} is not a quadguard sweep manifest; choose another --out folder"
                ) from None
            if old_hash != config_hash:
                raise SweepStoreError(
                    f"{root} already holds a different sweep ({_describe_difference(old_config, config)}); "
                    "run the same command to resume it, or choose another --out folder (or delete "
                    f"{root}) to start this one"
                )
            store = cls(root, manifest, lock)
        else:
            if any(p.name != cls.LOCK_NAME for p in root.iterdir()):
                raise SweepStoreError(
                    f"{root} exists, is not empty and holds no sweep manifest; choose another --out "
                    "folder or empty this one"
                )
            n = int(config["n"])
            manifest = {
                "format": FORMAT,
                "config": config,
                "config_hash": config_hash,
                "chunk_size": int(chunk_size),
                "n_chunks": -(-n // int(chunk_size)),
            }
            io.write_json(mpath, manifest)
            store = cls(root, manifest, lock)
        store.chunk_dir.mkdir(parents=True, exist_ok=True)
        for stale in store.chunk_dir.glob(".chunk-*.tmp"):  # left by a killed process
            stale.unlink(missing_ok=True)
        return store

    # -- chunks ---------------------------------------------------------------------

    def chunk_done(self, c: int) -> bool:
        """Chunk ``c`` is on disk and holds exactly its runs."""
        path = self.chunk_path(c)
        if not path.exists():
            return False
        try:
            runs = pq.read_table(path, columns=["run"]).column("run").to_pylist()
        except (OSError, pa.ArrowException):
            return False
        return runs == list(self.chunk_runs(c))

    def missing_chunks(self) -> list[int]:
        return [c for c in range(self.n_chunks) if not self.chunk_done(c)]

    def write_chunk(self, c: int, table: pa.Table) -> None:
        runs = table.column("run").to_pylist()
        if runs != list(self.chunk_runs(c)):
            raise AssertionError(f"chunk {c} holds runs {runs[:3]}..., expected {self.chunk_runs(c)}")
        write_parquet(self.chunk_path(c), table)

    def read_all(self) -> pa.Table:
        tables = [pq.read_table(self.chunk_path(c)) for c in range(self.n_chunks)]
        # a store resumed across versions may hold chunks without the newer columns (the
        # series): those read as nulls
        return pa.concat_tables(tables, promote_options="default").sort_by("run")

    def update_manifest(self, **fields) -> None:
        self.manifest.update(fields)
        io.write_json(self.root / "manifest.json", self.manifest)


__all__ = ["FORMAT", "Store", "SweepStoreError", "write_csv", "write_parquet"]
