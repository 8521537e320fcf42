"""Compile CasADi functions to native code, cached on disk by a hash of the generated C source.

Falls back to CasADi's virtual machine when no C compiler is available (or `TUNER_NO_COMPILE=1`).
Cache directory: `$TUNER_CACHE_DIR`, else `$XDG_CACHE_HOME/barrel-tuner`, else `~/.cache/barrel-tuner`.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

log = logging.getLogger(__name__)
# -fno-semantic-interposition lets gcc inline the CasADi helpers (casadi_sign, casadi_fabs...) of a
# shared library instead of calling them through the PLT; -fno-math-errno lets sqrt compile to one
# instruction. Neither changes a result (no -ffast-math: NaN and signed-zero semantics are kept).
CFLAGS = ("-O2", "-fno-math-errno", "-fno-semantic-interposition", "-fPIC", "-shared")


def cache_dir() -> Path:
    if d := os.environ.get("TUNER_CACHE_DIR"):
        return Path(d)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "barrel-tuner"


def compiler() -> str | None:
    if os.environ.get("TUNER_NO_COMPILE") == "1":
        return None
    return os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")


def compile_functions(name: str, functions: list[ca.Function], opt: str = "-O2") -> list[ca.Function]:
    """The same functions, loaded from a cached shared library (or returned as they are)."""
    flags = (opt, *CFLAGS[1:])
    cc = compiler()
    if cc is None:
        return functions
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        for f in functions:
            cg.add(f)
        cg.generate(tmp + os.sep)
        source = Path(tmp, f"{name}.c").read_bytes()
    digest = hashlib.sha256(source + " ".join(flags).encode() + str(ca.CasadiMeta.version()).encode()).hexdigest()[:20]
    directory = cache_dir()
    lib = directory / f"{name}-{digest}.so"
    if not lib.exists():
        directory.mkdir(parents=True, exist_ok=True)
        src = directory / f"{name}-{digest}.c"
        src.write_bytes(source)
        tmp_lib = lib.with_suffix(f".{os.getpid()}.tmp")
        try:
            subprocess.run([cc, *flags, str(src), "-o", str(tmp_lib), "-lm"], check=True, capture_output=True)
        except (OSError, subprocess.CalledProcessError) as exc:
            log.warning("C compilation failed (%s); using the CasADi virtual machine", exc)
            return functions
        os.replace(tmp_lib, lib)  # atomic: concurrent processes never load a half-written file
        src.unlink(missing_ok=True)
    return [ca.external(f.name(), str(lib)) for f in functions]
