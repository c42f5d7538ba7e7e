"""The project's own exception classes and the exit codes the command line gives them.

    exception           exit   what it means
    ValueError          2      bad input (a value, a key, a path that is not what it must be)
    CorruptFileError    1      a file the run reads is damaged or incomplete (names the file and what is wrong)
    OSError             1      the filesystem said no (unwritable, missing, disk full)
    DivergenceError     4      training diverged (names the quantity, the iteration, the last good checkpoint)
    KeyboardInterrupt   130    Ctrl-C / SIGINT

Imports the standard library only.
"""

from __future__ import annotations

import errno
import os

DIVERGED_EXIT = 4
INTERRUPTED_EXIT = 130


class CorruptFileError(OSError):
    """A file that exists but cannot be used as it is: unparsable, truncated, or at odds with the files
    beside it. ``str(e)`` is one line: ``PATH: what is wrong``."""

    def __init__(self, path: str | os.PathLike, problem: str):
        super().__init__(errno.EINVAL, problem, os.fspath(path))
        self.path, self.problem = os.fspath(path), problem

    def __str__(self) -> str:
        return f"{self.path}: {self.problem}"

    def __reduce__(self):  # picklable (Ray, multiprocessing) with its two arguments
        return (type(self), (self.path, self.problem))


class DivergenceError(RuntimeError):
    """Training produced a non-finite ``quantity`` at ``iteration``; ``checkpoint`` is the newest checkpoint
    taken before it (None: none was), kept as it is."""

    def __init__(self, quantity: str, iteration: int, checkpoint: str | None):
        self.quantity, self.iteration, self.checkpoint = quantity, int(iteration), checkpoint
        where = f"last good checkpoint: {checkpoint}" if checkpoint else "no checkpoint was taken before it"
        super().__init__(f"training diverged at iteration {iteration}: not finite: {quantity} ({where})")

    def __reduce__(self):
        return (type(self), (self.quantity, self.iteration, self.checkpoint))


def read_json(path: str | os.PathLike, what: str = "a JSON file", kind: type | None = dict):
    """The parsed content of ``path``; CorruptFileError naming the file when it is not valid JSON (or, with
    ``kind``, not a JSON value of that type); OSError as raised when it cannot be read."""
    import json

    with open(path, "rb") as f:
        raw = f.read()
    try:
        value = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CorruptFileError(path, f"not valid JSON ({e}); expected {what}") from None
    if kind is not None and not isinstance(value, kind):
        raise CorruptFileError(path, f"holds a JSON {type(value).__name__}, expected {what}")
    return value
