"""Child processes that die with their parent (the one ``PR_SET_PDEATHSIG`` helper), and Ctrl-C that is never lost.

Two kinds of children call :func:`die_with_parent` first thing: the CPU vector envs' spawned
workers (``agents/env_worker.py``) and the suite runner's training processes
(``suites/worker.py``). Killing a trainer or a runner at any moment then leaves no orphan
behind. Imports the standard library only.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
import warnings

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def die_with_parent(parent_pid: int | None = None) -> None:
    """Ask Linux to SIGKILL this process when its parent exits (a no-op on other platforms).

    ``parent_pid``: the parent to outlive no longer; default the ``multiprocessing`` parent of a
    spawned worker, else this process's parent now (``os.getppid()``). When that parent is already
    gone by the time the request takes effect, the process exits at once (status 1). The signal
    follows the parent THREAD that started the child, so start children from a thread that lives
    as long as they do (the main thread). A failing ``prctl`` is a warning, not an error.
    """
    if not sys.platform.startswith("linux"):
        return
    if parent_pid is None:
        parent = multiprocessing.parent_process()
        parent_pid = parent.pid if parent is not None else os.getppid()
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) != 0:
            warnings.warn(f"prctl(PR_SET_PDEATHSIG) failed: {os.strerror(ctypes.get_errno())}", stacklevel=2)
            return
    except (OSError, AttributeError) as e:
        warnings.warn(f"prctl(PR_SET_PDEATHSIG) unavailable: {e}", stacklevel=2)
        return
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)


# ------------------------------------------------------------------------------ Ctrl-C, never swallowed
_interrupted = False


def _on_sigint(signum, frame):
    global _interrupted
    _interrupted = True
    raise KeyboardInterrupt


def install_sigint_handler() -> None:
    """SIGINT raises KeyboardInterrupt as Python's default does, and also remembers that it came: an interrupt
    that lands inside a destructor (SAPIEN tearing a scene down between episodes) is printed by Python as
    "Exception ignored ..." and dropped, but :func:`check_interrupted` and the command line still see it. Main
    thread only (a no-op elsewhere)."""
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, _on_sigint)


def interrupted() -> bool:
    """Whether a SIGINT arrived since :func:`install_sigint_handler` (swallowed or not)."""
    return _interrupted


def check_interrupted() -> None:
    """Raise KeyboardInterrupt when a SIGINT arrived and was swallowed: long loops call it once per item."""
    if _interrupted:
        raise KeyboardInterrupt
