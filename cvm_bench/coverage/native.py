"""Native CPU kernels of the coverage maps: the per-cell loops in C, compiled once, loaded with ctypes.

The coverage paths' numpy and torch code marks ~1,800 cells per pose with a dozen full-array
passes (enumerate, gather, test, scatter, count). On the CPU that caps coverage near 15k
env-steps/s at 512 envs, and at one env the ~60 small numpy calls of a step cost more than their
work. The functions here do the same work in one pass each:

- ``reveal_bins``: for every (pose, bearing bin), the visible prefix of the bin's distance-sorted
  cell list (a binary search against the bin's wall distance), each of those cells cleared in the
  fog and the newly seen floor cells (fog value 2) counted per pose. The comparison is each path's
  own: the numpy reference's sort keys (``group * key_stride + min(hit, range)``, float64, as its
  ``searchsorted``) or the torch path's float32 ``dist <= hit``; so a path gives the same cells,
  bit for bit, with or without this module (tests/coverage/test_native.py holds them together).
- ``step_rays``: the per-step checks and sensor heights of the reference, then (``polar_rays``) its
  ray directions (the field of view's bearing bins), table groups and sensor cells, the same double
  operations as its numpy code; ``finish_step``: the counters, areas and the scan clip. The
  per-step ``reveal_and_scan`` of numpy poses is these two and ``reveal_bins`` around open3d's cast;
- ``slab_cast``: the torch path's 2-D ray-vs-box wall cast (kernels.slab_distances), the same
  float32 operations in the same order.

The source, ``native.c`` next to this module (package data), is compiled on first use with the
system C compiler (``$CC``, else ``cc``; see the flags in ``native.c``) into
``$CVM_BENCH_CACHE/native`` (default ``~/.cache/cvm_bench``), named by a hash of the source, the
flags and the platform; a second process reuses it. Without a compiler, or with ``CVM_BENCH_NATIVE=0``,
:func:`load` returns None and the coverage paths run their numpy / torch code (a warning says
why, once). Nothing is downloaded.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shlex
import shutil
import subprocess
import sys
import tempfile
import warnings
from importlib import resources
from pathlib import Path

__all__ = ["FLAGS", "library_path", "load", "source"]

FLAGS = ("-O3", "-std=c99", "-ffp-contract=off", "-shared", "-fPIC")


def source() -> str:
    """The C source, ``native.c`` of this package (shipped as package data)."""
    return resources.files(__package__).joinpath("native.c").read_text()



_P = ctypes.c_void_p
_I = ctypes.c_int64
_D = ctypes.c_double
_SIGNATURES = {
    "reveal_bins": [_I, _I, _P, _P, _I, _D, _D, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, _P, _I, _P],
    "step_rays": [_I, _I, _I, _P, _P, _P, _P, _P, _I, _P, _P, _P, _P, _I, _I, _D, _I, _I, _D, _P, _P, _P, _P, _P, _P,
                  _P, _P, _P, _P],
    "finish_step": [_I, _I, _P, _P, _P, _D, _P, _P, _I, _I, _I, _D, _P],
    "slab_cast": [_I, _I, _I, _P, _P, _P, _P, _P, _P, _P],
}

_state: dict = {}


def _cache_root() -> Path:
    from cvm_bench.io import cache_dir

    return cache_dir() / "native"


def library_path() -> Path:
    """Where the compiled library of this source, flags and platform lives (it may not exist yet)."""
    tag = hashlib.sha256(f"{source()}|{' '.join(FLAGS)}|{sys.platform}|{platform.machine()}".encode()).hexdigest()[:16]
    suffix = ".dll" if sys.platform == "win32" else ".so"
    return _cache_root() / f"coverage_{tag}{suffix}"


def _compile(path: Path) -> None:
    cc = shlex.split(os.environ.get("CC", "")) or [c for c in (shutil.which(n) for n in ("cc", "gcc", "clang")) if c][:1]
    if not cc:
        raise RuntimeError("no C compiler found (set $CC, or install one, e.g. `apt-get install gcc`)")
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
        src, out = Path(tmp) / "native.c", Path(tmp) / path.name
        src.write_text(source())
        cmd = [*cc, *FLAGS, "-o", str(out), str(src), "-lm"]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed: {res.stderr.strip()[:500]}")
        os.replace(out, path)  # atomic: another process sees no library or the whole one


def load():
    """The ctypes library of the kernels, compiled on first use; None when disabled
    (``CVM_BENCH_NATIVE=0``) or when it cannot be built (a warning says why, once per process)."""
    if os.environ.get("CVM_BENCH_NATIVE", "1").strip().lower() in ("0", "false", "no", "off"):
        return None
    if "lib" in _state:
        return _state["lib"]
    lib = None
    try:
        path = library_path()
        if not path.exists():
            _compile(path)
        lib = ctypes.CDLL(str(path))
        for name, args in _SIGNATURES.items():
            fn = getattr(lib, name)
            fn.argtypes, fn.restype = args, (_I if name == "step_rays" else None)
    except (OSError, RuntimeError) as e:
        warnings.warn(f"cvm_bench.coverage.native: the C kernels are not available ({e}); coverage runs "
                      f"its numpy / torch code, several times slower", RuntimeWarning, stacklevel=2)
        lib = None
    _state["lib"] = lib
    return lib
