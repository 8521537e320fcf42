"""Compile CasADi functions to native code, cached on disk by a hash of the generated C source.

Falls back to CasADi's virtual machine when no C compiler is available (or `TUNER_NO_COMPILE=1`).
The compiler flags (`-march` by `arch_flags`) are part of the cache key, so machines with other CPUs
sharing one cache directory never load each other's code.
Cache directory: `$TUNER_CACHE_DIR`, else `$XDG_CACHE_HOME/barrel-tuner`, else `~/.cache/barrel-tuner`.
Its `index/` maps a model structure (and `model_fingerprint`) to its library, so a model whose
code is on disk is loaded without building its CasADi graphs again.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, TypeVar

import casadi as ca
import numpy as np

T = TypeVar("T")

log = logging.getLogger(__name__)
# -fno-semantic-interposition lets gcc inline the CasADi helpers (casadi_sign, casadi_fabs...) of a
# shared library instead of calling them through the PLT; -fno-math-errno lets sqrt compile to one
# instruction. Neither changes a result (no -ffast-math: NaN and signed-zero semantics are kept).
CFLAGS = ("-O2", "-fno-math-errno", "-fno-semantic-interposition", "-fPIC", "-shared")
# x86-64-v3 (AVX2 + FMA) where this CPU has it: fused multiply-adds shorten the step's serial
# chain (~10 % faster rollouts); results then differ from a non-FMA build in the last bits.
# The derivative code (the gradient loop, the replay with sensitivities: 1-3.5 MB of C per model
# structure) is built at -O1: gcc takes 1.6-1.8x less time on it (a rig-30m gradient library:
# 16.7 s against 10.5 s) and it runs within 0-15 % of -O2 (12.6 ms against 10.8-12.7 ms per
# rig-30m gradient); the rollouts, the hot path of every search, stay at -O2.
DERIVATIVE_OPT = "-O1"
X86_64_V3 = frozenset({"avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "abm", "movbe", "xsave"})


def cache_dir() -> Path:
    if d := os.environ.get("TUNER_CACHE_DIR"):
        return Path(d)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "barrel-tuner"


def compiler() -> str | None:
    if os.environ.get("TUNER_NO_COMPILE") == "1":
        return None
    return os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")


@functools.lru_cache(maxsize=1)
def arch_flags() -> tuple[str, ...]:
    """`-march=...` for this machine: `$TUNER_MARCH` if set (`none`: no flag; else the value,
    e.g. `native`), else `x86-64-v3` on an x86-64 Linux CPU that has all of its features."""
    if march := os.environ.get("TUNER_MARCH"):
        return () if march == "none" else (f"-march={march}",)
    return ("-march=x86-64-v3",) if cpu_flags() >= X86_64_V3 else ()


def cpu_flags() -> frozenset[str]:
    """This CPU's feature flags (`/proc/cpuinfo`; empty when unknown or not x86-64 Linux)."""
    if platform.machine() not in ("x86_64", "AMD64"):
        return frozenset()
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return frozenset()
    return frozenset(next((line.split(":", 1)[1].split() for line in text.splitlines() if line.startswith("flags")), []))


@functools.lru_cache(maxsize=1)
def simd_cpu() -> bool:
    """AVX2 and FMA on this CPU and in the code compiled here (the compiler defines `__AVX2__`
    and `__FMA__` under `arch_flags`): what the SIMD lanes of `tuner.lanes` need."""
    cc = compiler()
    if cc is None or not {"avx2", "fma"} <= cpu_flags():
        return False
    try:
        out = subprocess.run([cc, *arch_flags(), "-dM", "-E", "-x", "c", os.devnull], check=True,
                             capture_output=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return False
    return "__AVX2__" in out and "__FMA__" in out


def code_flavour() -> str:
    """How models run here, for provenance: the compiler flags (the last bits of the results
    depend on them, e.g. FMA) or `casadi-vm`."""
    cc = compiler()
    if cc is None:
        return "casadi-vm"
    return " ".join((Path(cc).name, CFLAGS[0], *arch_flags(), *CFLAGS[1:3])) + f" (derivatives {DERIVATIVE_OPT})"


class KeyLocks:
    """One lock per key, made on first use: a cache of built things (a compiled model, a replay)
    that threads share takes the key's lock around its build, so one key is built once while
    other keys build beside it (`tuner.rollout.compiled`, `tuner.lanes.lane_model`,
    `tuner.replay.replayer`)."""

    def __init__(self) -> None:
        self._guard = threading.Lock()
        self._locks: dict[Any, threading.Lock] = {}

    def __call__(self, key: Any) -> threading.Lock:
        with self._guard:
            return self._locks.setdefault(key, threading.Lock())


def in_background(name: str, fn: Callable[..., T], *args: Any) -> Future[T]:
    """`fn(*args)` on a thread of its own (named `name`), its future returned; the thread ends
    with the call (builds that compile while the caller works: `prefetch_models`,
    `prefetch_replayer`, `prefetch_replayers`)."""
    pool = ThreadPoolExecutor(1, thread_name_prefix=name)
    future = pool.submit(fn, *args)
    pool.shutdown(wait=False)
    return future


def compile_library(
    name: str, functions: list[ca.Function], extra_flags: tuple[str, ...] = (), extra_source: str = "",
    libs: tuple[str, ...] = (), opt: str = CFLAGS[0],
) -> Path | None:
    """Generate C for `functions`, compile it once per machine (cached by a hash of the source
    and flags) and return the shared library's path; None when no compiler is available.
    `extra_flags` (e.g. `-ffp-contract=off`: no fused multiply-adds, the virtual machine's
    rounding) are added to the flags and to the cache key; `extra_source` is C appended to the
    generated code (it may call the generated functions by name); `libs` are linked after `-lm`
    (e.g. `-lmvec`, glibc's vector math); `opt` is the optimisation level (`DERIVATIVE_OPT` for
    the large derivative code)."""
    cc = compiler()
    if cc is None:
        return None
    flags = (opt, *arch_flags(), *extra_flags, *CFLAGS[1:])
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        for f in functions:
            cg.add(f)
        cg.generate(tmp + os.sep)
        source = Path(tmp, f"{name}.c").read_bytes() + extra_source.encode()
    digest = hashlib.sha256(source + " ".join(flags + libs).encode() + str(ca.CasadiMeta.version()).encode()).hexdigest()[:20]
    directory = cache_dir()
    lib = directory / f"{name}-{digest}.so"
    if not lib.exists():
        directory.mkdir(parents=True, exist_ok=True)
        src = directory / f"{name}-{digest}.{os.getpid()}.c"
        src.write_bytes(source)
        tmp_lib = lib.with_suffix(f".{os.getpid()}.tmp")
        started = time.monotonic()
        try:
            subprocess.run([cc, *flags, str(src), "-o", str(tmp_lib), "-lm", *libs], check=True, capture_output=True)
            log.info("compiled %s (%d kB of C, %s) in %.1f s", name, len(source) // 1000, opt,
                     time.monotonic() - started)
        except (OSError, subprocess.CalledProcessError) as exc:
            log.warning("C compilation failed (%s); using the CasADi virtual machine", exc)
            return None
        finally:
            src.unlink(missing_ok=True)
        os.replace(tmp_lib, lib)  # atomic: concurrent processes never load a half-written file
    return lib


@functools.lru_cache(maxsize=1)
def model_fingerprint() -> str:
    """Hash of everything the generated code of a model depends on besides its `ModelKey`: the
    Python sources that build the graphs (`models/`, `tuner/steps.py`, `tuner/rollout.py`,
    `tuner/lanes.py`, this module), CasADi's version, the compiler and its flags."""
    import models

    h = hashlib.sha256()
    here = Path(__file__).resolve().parent
    files = sorted(Path(models.__file__).resolve().parent.rglob("*.py")) + [here / f for f in ("steps.py", "rollout.py", "compile.py", "lanes.py")]
    for f in files:
        h.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
    h.update(" ".join((str(compiler()), *CFLAGS, DERIVATIVE_OPT, *arch_flags(), str(ca.CasadiMeta.version()))).encode())
    return h.hexdigest()[:20]


def _index_entry(name: str, key: str) -> Path:
    digest = hashlib.sha256(f"{name}\0{key}\0{model_fingerprint()}".encode()).hexdigest()[:24]
    return cache_dir() / "index" / f"{name}-{digest}"


def cached_library(name: str, key: str) -> Path | None:
    """The library compiled before for `name` and the model structure `key` (a `ModelKey` repr)
    under the current `model_fingerprint`, if it is still on disk: a model then loads its code
    without building its graphs (seconds) or generating C. None when not recorded or no compiler."""
    if compiler() is None:
        return None
    try:
        lib = cache_dir() / _index_entry(name, key).read_text().strip()
    except OSError:
        return None
    return lib if lib.is_file() else None


def record_library(name: str, key: str, lib: Path) -> None:
    """Remember `lib` as the code of `name` for `key` (see `cached_library`); atomic."""
    entry = _index_entry(name, key)
    try:
        entry.parent.mkdir(parents=True, exist_ok=True)
        tmp = entry.with_suffix(f".{os.getpid()}.{threading.get_ident()}.tmp")
        tmp.write_text(lib.name)
        os.replace(tmp, entry)
    except OSError as exc:  # a read-only cache: the model is rebuilt next time
        log.warning("cannot record the compiled model in %s: %s", entry, exc)


_INT = ctypes.c_longlong  # casadi_int
_REAL_P = ctypes.POINTER(ctypes.c_double)


class NativeFunction:
    """Direct call of one compiled, dense CasADi function through ctypes: no per-call work
    allocation, and the GIL is released while it runs (so threads run in parallel).

    Call with float64 arrays shaped as the function's inputs; returns fresh output arrays.
    Work memory is kept per thread."""

    def __init__(self, lib: Path, fn: ca.Function) -> None:
        self._dll = ctypes.CDLL(str(lib))
        name = fn.name()
        self._f = getattr(self._dll, name)
        self._f.restype = ctypes.c_int
        sizes = [_INT() for _ in range(4)]
        getattr(self._dll, f"{name}_work")(*[ctypes.byref(s) for s in sizes])
        self._sz = [int(s.value) for s in sizes]
        self.in_shapes = [(fn.size1_in(i), fn.size2_in(i)) for i in range(fn.n_in())]
        self.out_shapes = [(fn.size1_out(i), fn.size2_out(i)) for i in range(fn.n_out())]
        for i in range(fn.n_in()):
            if fn.nnz_in(i) != fn.numel_in(i):
                raise ValueError(f"{name}: input {i} is sparse")
        for i in range(fn.n_out()):
            if fn.nnz_out(i) != fn.numel_out(i):
                raise ValueError(f"{name}: output {i} is sparse")
        self._local = threading.local()

    def _work(self) -> tuple[Any, Any, Any, Any]:
        w = getattr(self._local, "work", None)
        if w is None:
            sz_arg, sz_res, sz_iw, sz_w = self._sz
            w = ((_REAL_P * max(sz_arg, 1))(), (_REAL_P * max(sz_res, 1))(), (_INT * max(sz_iw, 1))(),
                 (ctypes.c_double * max(sz_w, 1))())
            self._local.work = w
        return w

    def __call__(self, *args: Any) -> list[np.ndarray]:
        arg, res, iw, w = self._work()
        keep = []
        for i, (a, shape) in enumerate(zip(args, self.in_shapes, strict=True)):
            x = np.asfortranarray(np.asarray(a, dtype=np.float64).reshape(shape, order="F"))
            keep.append(x)
            arg[i] = x.ctypes.data_as(_REAL_P)
        outs = [np.empty(shape, order="F") for shape in self.out_shapes]
        for i, o in enumerate(outs):
            res[i] = o.ctypes.data_as(_REAL_P)
        if self._f(arg, res, iw, w, 0) != 0:
            raise RuntimeError(f"native call {self._f.__name__} failed")
        return outs
