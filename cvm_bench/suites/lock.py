"""The run folder's lock: at most one process trains a run directory at a time.

Every trainer of a run (the suite runner's worker, ``cvm-bench train``) takes an exclusive,
non-blocking ``flock`` on ``RUN_DIR/.lock`` before touching the folder and holds it while it
trains. The kernel drops the lock when the process dies, however it dies, so a killed trainer
never leaves a stale lock behind. A second process finds the lock held and backs off: the
worker exits with ``BUSY_EXIT`` and the runner reports the run as ``busy`` instead of writing
into it.
"""

from __future__ import annotations

import fcntl
from pathlib import Path
from typing import IO

LOCK_NAME = ".lock"
"""The lock file in a run directory (its content is never read)."""
BUSY_EXIT = 75
"""The worker's exit code when another process holds the lock (EX_TEMPFAIL: try again later)."""


def acquire_run_lock(run_dir: str | Path) -> IO | None:
    """Take the exclusive, non-blocking ``flock`` on ``RUN_DIR/.lock`` that every trainer of a run holds.

    Returns the open lock file (keep it open while training; the lock dies with the process) or None
    when another process holds it.
    """
    lock = open(Path(run_dir) / LOCK_NAME, "a+")  # noqa: SIM115  (a lock, not content)
    try:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.close()
        return None
    return lock


def busy_message(run_dir: str | Path) -> str:
    """The line a process prints when it backs off a run another process is training."""
    d = Path(run_dir)
    return f"{d}: another process is training this run (lock {d / LOCK_NAME} is held)"
