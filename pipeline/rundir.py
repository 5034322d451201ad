"""The run directory: one folder per stage, manifests, atomic outputs and a lock.

A stage writes into ``<run_dir>/.<stage>.tmp-<pid>/``; only when it has finished and
its ``manifest.json`` is written is that folder renamed to ``<run_dir>/<stage>/``. A
killed stage therefore never leaves a folder that looks complete, and a rerun ignores
(and removes) the leftovers.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from pipeline.errors import UserError

MANIFEST = "manifest.json"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n").encode())


def write_parquet(df, path: Path) -> None:
    """``DataFrame.to_parquet`` through a temporary name and a rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    df.to_parquet(tmp, index=False)
    os.replace(tmp, path)


def config_hash(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def tree_fingerprint(root: Path) -> str:
    """Cheap fingerprint of a folder: relative path, size and mtime of every file (of a
    single file, such as ``label.overrides``: its content)."""
    root = Path(root)
    h = hashlib.sha256()
    if root.is_file():
        h.update(root.read_bytes())
        return h.hexdigest()[:16]
    for p in sorted(root.rglob("*")):
        if p.is_file():
            st = p.stat()
            h.update(f"{p.relative_to(root)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()[:16]


def list_outputs(folder: Path) -> list[dict[str, Any]]:
    folder = Path(folder)
    return [
        {"path": str(p.relative_to(folder)), "bytes": p.stat().st_size}
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != MANIFEST
    ]


class RunDir:
    """A run directory. ``stage_dir(name)`` is where a finished stage's outputs live."""

    def __init__(self, path: str | Path):
        self.path = Path(path).expanduser().resolve()

    def stage_dir(self, name: str) -> Path:
        return self.path / name

    def manifest(self, name: str) -> dict[str, Any] | None:
        """The stage's manifest if the stage finished, else None (a broken one counts as absent)."""
        p = self.stage_dir(name) / MANIFEST
        try:
            m = json.loads(p.read_text())
        except (OSError, ValueError):
            return None
        if m.get("status") != "complete":
            return None
        # every listed output must still be there with its size
        for out in m.get("outputs", []):
            q = self.stage_dir(name) / out["path"]
            if not q.is_file() or q.stat().st_size != out["bytes"]:
                return None
        return m

    def check_writable(self) -> None:
        """Create the run directory; a one-line error when that is impossible."""
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            probe = self.path / f".write-test-{os.getpid()}"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as e:
            raise UserError(
                f"run_dir={self.path} is not writable ({e.strerror}); choose another run_dir=PATH"
            ) from None

    def clean_leftovers(self, name: str) -> None:
        for p in self.path.glob(f".{name}.tmp-*"):
            shutil.rmtree(p, ignore_errors=True)
        for p in self.path.glob(f".{name}.old-*"):
            shutil.rmtree(p, ignore_errors=True)

    def new_tmp(self, name: str) -> Path:
        self.clean_leftovers(name)
        tmp = self.path / f".{name}.tmp-{os.getpid()}"
        tmp.mkdir(parents=True)
        return tmp

    def commit(self, name: str, tmp: Path) -> Path:
        """Swap a finished temporary stage folder into place."""
        final = self.stage_dir(name)
        old = None
        if final.exists():
            old = self.path / f".{name}.old-{os.getpid()}"
            os.replace(final, old)
        os.replace(tmp, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return final

    @contextmanager
    def lock(self, wait: bool = False):
        """Hold an exclusive lock on the run directory for the duration of a run; ``wait``:
        block until another holder lets go (a sweep's jobs sharing a row's labels) instead
        of refusing.

        A ``.lock`` hard-linked with another run directory's (a ``cp -al`` copy) would lock both
        directories at once: the first run that holds it gives its directory a ``.lock`` of its
        own. A holder whose ``.lock`` was replaced while it waited locks the new one."""
        self.path.mkdir(parents=True, exist_ok=True)
        lock_path = self.path / ".lock"
        while True:
            f = open(lock_path, "a+")
            try:
                fcntl.flock(f, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                f.close()
                if e.errno in (errno.EAGAIN, errno.EACCES):
                    holder = lock_path.read_text().strip() or "another process"
                    shared = (" (its .lock is hard-linked with another run directory's: if no run is using this "
                              f"one, delete {lock_path})") if os.stat(lock_path).st_nlink > 1 else ""
                    raise UserError(
                        f"run_dir={self.path} is in use by another pipeline run ({holder}){shared}; "
                        "wait for it to finish or choose another run_dir=PATH"
                    ) from None
                raise
            held = os.fstat(f.fileno())
            if held.st_ino != os.stat(lock_path).st_ino:  # replaced while this process waited
                f.close()
                continue
            if held.st_nlink > 1:  # shared with a copy: this directory gets a .lock of its own
                fd, fresh = tempfile.mkstemp(dir=self.path, prefix=".lock.tmp-")
                os.close(fd)
                os.replace(fresh, lock_path)
                f.close()
                continue
            break
        try:
            f.seek(0)
            f.truncate()
            f.write(f"pid {os.getpid()}")
            f.flush()
            yield
        finally:
            f.close()
