"""Native CPU kernels of the coverage maps: the per-cell loops in C (``native.c``), compiled once,
loaded with ctypes behind typed bindings.

The coverage paths' numpy and torch code marks ~1,800 cells per pose with a dozen full-array
passes (enumerate, gather, test, scatter, count). On the CPU that caps coverage near 15k
env-steps/s at 512 envs, and at one env the ~60 small numpy calls of a step cost more than their
work. The kernels of ``native.c`` do the same work in one pass each:

- ``reveal_bins``: for every (pose, bearing bin), the visible prefix of the bin's distance-sorted
  cell list (a binary search against the bin's wall distance), each of those cells cleared in the
  fog and the newly seen floor cells (fog value 2) counted per pose. The comparison is each path's
  own: the numpy reference's sort keys (``group * key_stride + min(hit, range)``, float64, as its
  ``searchsorted``) or the torch path's float32 ``dist <= hit``; so a path gives the same cells,
  bit for bit, with or without this module (tests/coverage/test_native.py holds them together).
- ``step_rays``: the per-step checks and sensor heights of the reference, then its ray directions
  (the field of view's bearing bins), table groups and sensor cells, the same double operations as
  its numpy code; ``finish_step``: the counters, areas and the scan clip. The per-step
  ``reveal_and_scan`` of :class:`~cvm_bench.coverage.fog.NativeCoverage` is these two and
  ``reveal_bins`` around open3d's cast;
- ``slab_cast``: the torch path's 2-D ray-vs-box wall cast (kernels.slab_distances), the same
  float32 operations in the same order; ``floor_cast`` the same against each pose's own floor of the
  (N, F, M, 4) wall table (no gathered copy of the walls per call);
- ``torch_reveal``: the whole of :class:`~cvm_bench.coverage.fog_torch.TorchCoverage`'s per-step
  reveal (bins, rays, cast, clip, visible prefixes, fog, counters), one pose at a time so that its
  rays, distances and cells stay in the cache; the same float32 / float64 operations as its torch code.

Bindings: :data:`SIGNATURES` gives every exported function's return type and parameters (name and
ctypes type, arrays as typed pointers with their direction); :func:`load` sets each function's
``argtypes`` / ``restype`` from it, after checking it against the prototypes in ``native.c`` (a
parameter moved on one side only is an error naming it, never a silent misread). A
:class:`Kernel` takes keyword arguments only and turns numpy arrays and CPU torch tensors into
pointers after checking their dtype, layout and (for outputs) writability; :meth:`Kernel.bind`
does that once for the arguments that stay fixed across calls (tables, maps, work buffers), so a
per-step call converts only the few that change.

The source is compiled on first use with the system C compiler (``$CC``, else ``cc``; see the
flags in ``native.c``) into ``$CVM_BENCH_CACHE/native`` (default ``~/.cache/cvm_bench``), named by
a hash of the source, the flags and the platform; a second process reuses it. Without a compiler,
or with ``CVM_BENCH_NATIVE=0``, :func:`load` returns None and the coverage paths run their numpy /
torch code (a warning says why, once). Nothing is downloaded.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import warnings
from importlib import resources
from pathlib import Path
from typing import NamedTuple

import numpy as np

__all__ = ["SIGNATURES", "Array", "BindingError", "Bound", "Kernel", "KernelLibrary", "Kernels", "check_signatures",
           "compare_signatures", "compile_library", "compiler", "disabled", "library_file", "library_path", "load",
           "load_once", "source"]

FLAGS = ("-O3", "-std=c99", "-ffp-contract=off", "-shared", "-fPIC")


class Array(NamedTuple):
    """An array parameter: ``pointer`` (``ctypes.POINTER(ctype)``) to ``ctype`` elements; ``writes``: the
    kernel writes through it (not ``const`` in C), so a read-only array is refused."""

    ctype: type
    writes: bool
    pointer: type


_i64, _f64, _f32, _i32, _u8 = ctypes.c_int64, ctypes.c_double, ctypes.c_float, ctypes.c_int32, ctypes.c_uint8


def _in(t) -> Array:
    return Array(t, False, ctypes.POINTER(t))


def _out(t) -> Array:
    return Array(t, True, ctypes.POINTER(t))


# name: (restype, ((parameter, ctypes scalar type or Array), ...)), in native.c's order
SIGNATURES: dict[str, tuple[type | None, tuple[tuple[str, type | Array], ...]]] = {
    "reveal_bins": (None, (
        ("P", _i64), ("B", _i64), ("group", _in(_i64)), ("hit", _in(_f32)), ("hs", _i64), ("rng", _f64),
        ("stride", _f64), ("keys", _in(_f64)), ("dist", _in(_f32)), ("start", _in(_i64)), ("off", _in(_i32)),
        ("base", _in(_i64)), ("di", _in(_i32)), ("dj", _in(_i32)), ("ci", _in(_i64)), ("cj", _in(_i64)),
        ("h", _in(_i64)), ("w", _in(_i64)), ("fog", _out(_u8)), ("fog_len", _i64), ("new_cells", _out(_i64)))),
    "step_rays": (_i64, (
        ("P", _i64), ("B", _i64), ("K", _i64), ("x", _in(_f64)), ("y", _in(_f64)), ("yaw", _in(_f64)),
        ("fl", _in(_i64)), ("ray_z", _in(_f64)), ("F", _i64), ("z", _out(_f64)), ("ox", _in(_f64)),
        ("oy", _in(_f64)), ("env_base", _in(_i64)), ("hw", _i64), ("wmax", _i64), ("inv_cell", _f64), ("q", _i64),
        ("nb", _i64), ("dtheta", _f64), ("sector", _in(_i64)), ("cos_t", _in(_f64)), ("sin_t", _in(_f64)),
        ("scan_cos", _in(_f64)), ("scan_sin", _in(_f64)), ("rays", _out(_f32)), ("group", _out(_i64)),
        ("base", _out(_i64)), ("ci", _out(_i64)), ("cj", _out(_i64)))),
    "finish_step": (None, (
        ("P", _i64), ("F", _i64), ("new_cells", _out(_i64)), ("fl", _in(_i64)), ("revealed", _out(_i64)),
        ("cell_area", _f64), ("area", _out(_f32)), ("hit", _in(_f32)), ("hs", _i64), ("off", _i64), ("K", _i64),
        ("rng", _f64), ("scan", _out(_f32)))),
    "slab_cast": (None, (
        ("P", _i64), ("R", _i64), ("M", _i64), ("px", _in(_f32)), ("py", _in(_f32)), ("cs", _in(_f32)),
        ("sn", _in(_f32)), ("boxes", _in(_f32)), ("out", _out(_f32)), ("work", _out(_f32)))),
    "floor_cast": (None, (
        ("P", _i64), ("R", _i64), ("F", _i64), ("M", _i64), ("px", _in(_f32)), ("py", _in(_f32)), ("fl", _in(_i64)),
        ("cs", _in(_f32)), ("sn", _in(_f32)), ("walls", _in(_f32)), ("out", _out(_f32)), ("work", _out(_f32)))),
    "torch_reveal": (_i64, (
        ("P", _i64), ("B", _i64), ("K", _i64), ("x", _in(_f64)), ("y", _in(_f64)), ("yaw", _in(_f64)),
        ("fl", _in(_i64)), ("origin", _in(_f64)), ("shape", _in(_i64)), ("env_base", _in(_i64)), ("F", _i64),
        ("h", _i64), ("w", _i64), ("M", _i64), ("walls", _in(_f32)), ("nb", _i64), ("dtheta", _f64),
        ("sector", _in(_i64)), ("cos_t", _in(_f32)), ("sin_t", _in(_f32)), ("scan_cs", _in(_f32)),
        ("scan_sn", _in(_f32)), ("inv_cell", _f64), ("q", _i64), ("rng", _f64), ("dist", _in(_f32)),
        ("start", _in(_i64)), ("off", _in(_i32)), ("fog", _out(_u8)), ("fog_len", _i64), ("new_cells", _out(_i64)),
        ("revealed", _out(_i64)), ("scan", _out(_f32)), ("work", _out(_f32)))),
}

_C_TYPES = {"int64_t": _i64, "double": _f64, "float": _f32, "int32_t": _i32, "uint8_t": _u8}
_NUMPY = {_i64: np.dtype(np.int64), _f64: np.dtype(np.float64), _f32: np.dtype(np.float32),
          _i32: np.dtype(np.int32), _u8: np.dtype(np.uint8)}
_TORCH: dict = {}  # the same for torch dtypes, filled on the first tensor (torch is not imported here)
_TENSOR_TYPE: list = [None]  # torch.Tensor once a tensor was seen: the exact-type test of _pointer


class BindingError(TypeError):
    """:data:`SIGNATURES` and ``native.c`` disagree (a programming error: never a reason to fall back)."""


def source() -> str:
    """The C source, ``native.c`` of this package (shipped as package data)."""
    return resources.files(__package__).joinpath("native.c").read_text()


def _prototypes(src: str) -> dict[str, tuple[type | None, list[tuple[str, type | Array]]]]:
    """The exported (non-static) function definitions of ``src``: name -> (restype, parameters), in the
    same form as :data:`SIGNATURES`. Knows the few C types the kernels use, nothing more."""
    out = {}
    src = re.sub(r"/\*.*?\*/", " ", src, flags=re.S)
    for m in re.finditer(r"^(static\s+)?(\w+)\s+(\w+)\s*\(([^)]*)\)\s*\{", src, flags=re.M):
        if m.group(1):
            continue
        ret, name, params = m.group(2), m.group(3), []
        for decl in m.group(4).split(","):
            p = re.fullmatch(r"\s*(const\s+)?(\w+)\s*(\*?)\s*(\w+)\s*", decl)
            if p is None or p.group(2) not in _C_TYPES:
                raise BindingError(f"native.c: {name}: cannot read parameter {decl.strip()!r}")
            t = _C_TYPES[p.group(2)]
            params.append((p.group(4), (_out(t) if not p.group(1) else _in(t)) if p.group(3) else t))
        out[name] = (None if ret == "void" else _C_TYPES[ret], params)
    return out


def compare_signatures(file: str, src: str, signatures: dict) -> None:
    """Raise :class:`BindingError` unless ``signatures`` declares exactly the exported functions of ``src``
    (the C file ``file``), each with its return type and its parameters' names, types, directions and order."""
    def show(t):
        if isinstance(t, Array):
            return f"{'' if t.writes else 'const '}{t.ctype.__name__} *"
        return "void" if t is None else t.__name__

    found = _prototypes(src)
    if set(found) != set(signatures):
        raise BindingError(f"{file} exports {sorted(found)} but the bindings declare {sorted(signatures)}")
    for name, (ret, params) in signatures.items():
        c_ret, c_params = found[name]
        if c_ret is not ret:
            raise BindingError(f"{name} returns {show(c_ret)} in {file}, {show(ret)} in the bindings")
        if len(c_params) != len(params):
            raise BindingError(f"{name} takes {len(c_params)} parameters in {file}, {len(params)} in the bindings")
        for i, ((cn, ct), (pn, pt)) in enumerate(zip(c_params, params)):
            if cn != pn or ct != pt:
                raise BindingError(f"{name} parameter {i}: {file} has {show(ct)} {cn}, the bindings "
                                   f"{show(pt)} {pn}")


def check_signatures(src: str) -> None:
    """Raise :class:`BindingError` unless :data:`SIGNATURES` declares exactly the exported functions of
    ``src``, each with its return type and its parameters' names, types, directions and order."""
    compare_signatures("native.c", src, SIGNATURES)


def _torch_dtype(ctype):
    """The torch dtype of a ctypes element type; only asked with a tensor in hand (so torch is imported)."""
    if not _TORCH:
        torch = sys.modules["torch"]
        _TORCH.update({_i64: torch.int64, _f64: torch.float64, _f32: torch.float32, _i32: torch.int32,
                       _u8: torch.uint8})
    return _TORCH[ctype]


def _pointer(kernel: str, name: str, spec: Array, value):
    """``value``'s first element as a ``spec.ctype`` object sharing its memory (None: NULL), which ctypes
    passes by reference to the typed pointer parameter: a numpy array or a CPU torch tensor,
    C-contiguous, of spec's element type, writable when the kernel writes through it; anything else
    raises TypeError. (A typed object, not an address: ctypes itself refuses one of another element
    type; and ``from_buffer`` / ``from_address`` cost a fraction of ``ndarray.ctypes.data_as``.) The
    caller keeps ``value`` alive while the pointer is in use. Runs for every array argument of every
    call: the exact types are tested first, and each branch is inline."""
    if value is None:
        return None
    tp = type(value)
    if tp is _TENSOR_TYPE[0] or (tp is not np.ndarray and _is_tensor(value)):
        want = _TORCH.get(spec.ctype) or _torch_dtype(spec.ctype)
        if value.dtype is not want or not value.is_contiguous() or not value.is_cpu:  # dtypes are singletons
            raise TypeError(f"{kernel}({name}=...) needs a contiguous CPU {want} tensor, got {value.dtype} on "
                            f"{value.device} (contiguous={value.is_contiguous()})")
        return spec.ctype.from_address(value.data_ptr())
    if tp is np.ndarray or isinstance(value, np.ndarray):
        flags = value.flags
        if value.dtype != _NUMPY[spec.ctype] or not flags.c_contiguous or (spec.writes and not flags.writeable):
            raise TypeError(f"{kernel}({name}=...) needs a C-contiguous{' writable' if spec.writes else ''} "
                            f"{_NUMPY[spec.ctype]} array, got {value.dtype} with c_contiguous={flags.c_contiguous}, "
                            f"writeable={flags.writeable}")
        if flags.writeable and value.size:
            return spec.ctype.from_buffer(value)  # keeps value alive
        return spec.ctype.from_address(value.ctypes.data)  # read-only or empty: from_buffer refuses these
    raise TypeError(f"{kernel}({name}=...) needs a numpy array or a torch tensor, got {tp.__name__}")


def _is_tensor(value) -> bool:
    """Whether value is a torch tensor (then torch is imported: this module never imports it)."""
    torch = sys.modules.get("torch")
    if torch is None or not isinstance(value, torch.Tensor):
        return False
    _TENSOR_TYPE[0] = torch.Tensor  # the exact-type test of _pointer from now on
    return True


def _mismatch(kernel: str, want, got) -> TypeError:
    missing, extra = sorted(set(want) - set(got)), sorted(set(got) - set(want))
    return TypeError(f"{kernel}(): missing arguments {missing}, unknown or already bound {extra}")


class Kernel:
    """One C function of ``native.c`` with its declared types; call it with keyword arguments only.

    ``kernel(P=..., group=array, ...)``: every parameter named, arrays as numpy arrays or CPU torch
    tensors (checked by :func:`_pointer`: dtype, layout, writability), scalars as Python numbers.
    Returns the C return value (None for void). :meth:`bind` fixes some arguments once.
    """

    def __init__(self, fn, name: str, restype, params):
        self.name = name
        self.params = tuple(params)
        self.names = frozenset(n for n, _ in self.params)
        # per parameter: its Array (converted by _pointer) or None for a scalar (passed as it is: ctypes
        # refuses a float for an integer, or a pointer for a number)
        self.arrays = tuple(t if isinstance(t, Array) else None for _, t in self.params)
        fn.argtypes = [t.pointer if isinstance(t, Array) else t for _, t in self.params]
        fn.restype = restype
        self.fn = fn  # the ctypes function, typed

    def __call__(self, **kwargs):
        if kwargs.keys() != self.names:
            raise _mismatch(self.name, self.names, kwargs)
        name = self.name
        return self.fn(*[kwargs[n] if a is None else _pointer(name, n, a, kwargs[n])
                         for (n, _), a in zip(self.params, self.arrays)])

    def bind(self, **fixed) -> Bound:
        """A :class:`Bound` call with ``fixed`` arguments converted now; the others are given per call."""
        return Bound(self, fixed)


class Bound:
    """A :class:`Kernel` call with some arguments fixed (converted once, their arrays kept alive here).
    Calling it with exactly the remaining ones, by keyword, runs the kernel; :meth:`bind` fixes more.
    A missing, repeated or unknown argument raises TypeError."""

    def __init__(self, kernel: Kernel, fixed: dict, parent: Bound | None = None):
        self.kernel = kernel
        # args: the converted argument list (None at free slots); keep: the arrays the fixed pointers point into
        self.args = [None] * len(kernel.params) if parent is None else list(parent.args)
        self.keep = {} if parent is None else dict(parent.keep)
        free = {n: i for i, (n, _) in enumerate(kernel.params)} if parent is None else dict(parent.free)
        for name, value in fixed.items():
            i = free.pop(name, None)
            if i is None:
                raise TypeError(f"{kernel.name}() has no parameter {name!r} left to bind")
            a = kernel.arrays[i]
            self.args[i] = value if a is None else _pointer(kernel.name, name, a, value)
            self.keep[name] = value
        self.free = free  # name -> slot of the arguments each call gives
        self._slots = tuple((i, n, kernel.arrays[i]) for n, i in free.items())

    def bind(self, **more) -> Bound:
        """This call with ``more`` arguments fixed as well (the ones fixed here are not converted again)."""
        return Bound(self.kernel, more, self)

    def __call__(self, **kwargs):
        if kwargs.keys() != self.free.keys():
            raise _mismatch(self.kernel.name, self.free, kwargs)
        args = self.args.copy()
        name = self.kernel.name
        for i, n, a in self._slots:
            args[i] = kwargs[n] if a is None else _pointer(name, n, a, kwargs[n])
        return self.kernel.fn(*args)


class KernelLibrary:
    """A loaded library: one :class:`Kernel` attribute per function of the subclass's ``signatures``."""

    signatures: dict = {}

    def __init__(self, lib: ctypes.CDLL, path: Path):
        self.path = path
        for name, (ret, params) in self.signatures.items():
            setattr(self, name, Kernel(getattr(lib, name), name, ret, params))


class Kernels(KernelLibrary):
    """The coverage library: one :class:`Kernel` attribute per function of :data:`SIGNATURES`."""

    signatures = SIGNATURES
    reveal_bins: Kernel
    step_rays: Kernel
    finish_step: Kernel
    slab_cast: Kernel
    floor_cast: Kernel
    torch_reveal: Kernel


_state: dict = {}


def disabled() -> bool:
    """Whether ``CVM_BENCH_NATIVE`` turns the C kernels off (0 / false / no / off)."""
    return os.environ.get("CVM_BENCH_NATIVE", "1").strip().lower() in ("0", "false", "no", "off")


def compiler() -> list[str] | None:
    """The C compiler command: ``$CC`` (split as a shell would), else the first of cc, gcc, clang found; None if none."""
    return shlex.split(os.environ.get("CC", "")) or [c for c in (shutil.which(n) for n in ("cc", "gcc", "clang")) if c][:1] \
        or None


def library_file(prefix: str, src: str, flags) -> Path:
    """Where the library compiled from ``src`` with ``flags`` on this platform lives in the cache (it may not
    exist yet): ``<cache>/native/<prefix>_<hash>.so``."""
    from cvm_bench.io import cache_dir

    tag = hashlib.sha256(f"{src}|{' '.join(flags)}|{sys.platform}|{platform.machine()}".encode()).hexdigest()[:16]
    return cache_dir() / "native" / f"{prefix}_{tag}{'.dll' if sys.platform == 'win32' else '.so'}"


def compile_library(path: Path, src: str, filename: str, flags) -> None:
    """Compile ``src`` (written as ``filename``) into the shared library ``path``, atomically."""
    cc = compiler()
    if not cc:
        raise RuntimeError("no C compiler found (set $CC, or install one, e.g. `apt-get install gcc`)")
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
        src_path, out = Path(tmp) / filename, Path(tmp) / path.name
        src_path.write_text(src)
        cmd = [*cc, *flags, "-o", str(out), str(src_path), "-lm"]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed: {res.stderr.strip()[:500]}")
        os.replace(out, path)  # atomic: another process sees no library or the whole one


def load_once(state: dict, check, build, unavailable: str):
    """The cached load of a kernel library: None when :func:`disabled`; else ``state["lib"]``, made once by
    ``check()`` (bindings against the C: raises, a programming error must not pass as a missing compiler)
    and ``build()`` (compile if needed, load), or None with one warning (``unavailable`` formatted with the
    reason) when it cannot be built."""
    if disabled():
        return None
    if "lib" in state:
        return state["lib"]
    check()
    lib = None
    try:
        lib = build()
    except (OSError, RuntimeError) as e:
        warnings.warn(unavailable.format(e), RuntimeWarning, stacklevel=3)
    state["lib"] = lib
    return lib


def library_path() -> Path:
    """Where the compiled library of this source, flags and platform lives (it may not exist yet)."""
    return library_file("coverage", source(), FLAGS)


def _compile(path: Path) -> None:
    compile_library(path, source(), "native.c", FLAGS)


def load() -> Kernels | None:
    """The kernels, compiled on first use; None when disabled (``CVM_BENCH_NATIVE=0``) or when they cannot
    be built (a warning says why, once per process). Raises :class:`BindingError` when the bindings and
    ``native.c`` disagree."""
    def build() -> Kernels:
        path = library_path()
        if not path.exists():
            _compile(path)
        return Kernels(ctypes.CDLL(str(path)), path)

    return load_once(_state, lambda: check_signatures(source()), build,
                     "cvm_bench.coverage.native: the C kernels are not available ({}); coverage runs "
                     "its numpy / torch code, several times slower")
