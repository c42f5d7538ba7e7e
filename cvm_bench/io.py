"""Atomic file writes: the one way cvm-bench writes a file another process may read.

Every writer goes through ``atomic_write``: the bytes go to a uniquely named temporary
file in the same directory, are flushed and fsync'ed, and the temporary file is renamed
over the destination (``os.replace`` is atomic on POSIX). A reader therefore sees the old
file or the new one, never a torn one, and a failure (full disk, read-only filesystem,
a kill between the write and the rename) leaves no temporary file behind: it is removed
before the error propagates. A kill -9 in the middle can leave a ``.NAME.*.tmp`` file;
it is never read, and the next successful write of NAME does not depend on it.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any


def cache_dir() -> Path:
    """Root of cvm-bench's caches (meshes, datasets, compiled kernels): ``$CVM_BENCH_CACHE`` or
    ``~/.cache/cvm_bench``."""
    root = os.environ.get("CVM_BENCH_CACHE")
    return Path(root).expanduser() if root else Path.home() / ".cache" / "cvm_bench"


def atomic_write(path: str | Path, write: Callable[[IO[bytes]], Any]) -> None:
    """Call ``write(f)`` on a binary temp file next to ``path``, then rename it to ``path``.

    Raises the OSError of a failed write or rename (the temp file is removed first).
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        if isinstance(e, OSError) and e.filename is None:  # a failed write names no file: name the target
            raise OSError(e.errno, e.strerror, str(path)) from e
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    atomic_write(path, lambda f: f.write(data))


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | Path, obj: Any, indent: int | None = 2) -> None:
    """Write ``obj`` as JSON (with a trailing newline) to ``path`` atomically."""
    atomic_write_text(path, json.dumps(obj, indent=indent, default=str) + "\n")


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save(obj)`` to ``path`` atomically. Serialised in memory first, then written as bytes: a full disk
    is then the OSError it is (ENOSPC, naming ``path``), not the RuntimeError torch's own writer raises
    ("unexpected pos ...")."""
    import io

    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    atomic_write_bytes(path, buf.getbuffer())
