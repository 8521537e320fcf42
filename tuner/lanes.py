"""Batch rollouts in SIMD lanes: `LANES` rollouts of one model structure advanced together, one
per lane of the CPU's vector registers (AVX2: four doubles per instruction).

    lm = lane_model(key)                          # None: no SIMD here (see `simd_enabled`)
    S = lm.summaries(G, [inputs_0, ...], threads) # (len(SUMMARY), B): column b = G[:, b] on inputs_b

Each lane is a (gain vector, scenario inputs) pair of the same `ModelKey`: candidates of one
scenario, scenarios of one candidate, or any mix. The code is generated from the compiled step's
own functions (`tuner.steps.build_step(key)`: `fast`, `pre`, `init`) and the summary accumulators
of `models.metrics`, so every size (state, columns, parameters, accumulators) comes from those
functions; nothing here knows the state layout.

Generated C (one library per structure, cached like the scalar one):

- `setup` (scalar, once per lane): `d = pre(g, p)`, `X0 = init(g, p, noise_0)`, the accumulators'
  start and the per-lane constants of the loop (`180/(pi r)`, `Qr`, the in-place window).
- `step` (the loop body): the sample step with the accumulator update, one SX instruction per C
  statement, inside `#pragma omp simd` over the lanes; the state, inputs and constants are in
  structure-of-arrays layout (`X[i*LANES + lane]`), so each statement is one vector instruction.
  Transcendentals call glibc's libmvec (`_ZGVdN4v_cos`, `exp`, `tanh`, `log1p`: declared
  `omp declare simd` here, as glibc's `math.h` only does under `-ffast-math`, which is not used);
  `sqrt`, `floor`, `fabs`, `fmin`/`fmax` (C99 NaN rules, written as selects) are exact vector
  instructions. Flags: the scalar library's plus `-fopenmp-simd` and `-fno-trapping-math` (lets
  gcc vectorise `floor` as `vroundpd`; no value changes, exceptions are masked anyway).
- `finish` (scalar, once per lane): the accumulators -> `SUMMARY`.
- `lanes_summary`: the driver. Per sample it gathers each lane's input column (lanes may come
  from different scenarios) into the structure-of-arrays column and runs `step`; every
  `CHECK_EVERY` samples it masks lanes whose checksum accumulator went non-finite (diverged:
  their accumulators are frozen as they were at that check, so a lane's result never depends on
  its neighbours; their state restarts from the lane's start, since NaN or inf arguments send
  the whole vector's libmvec call to its scalar fallback) and stops once every lane is masked.
  Padding lanes of a short last group (copies of its last pair) start masked. `exp` goes
  through `_WRAPPERS` (libmvec's fast path for every finite argument).

A lane's arithmetic is the scalar rollout's, instruction by instruction, except the vector math
functions (libmvec's are within 4 ULP, glibc's scalar ones within 1; docs/simulation.md has the
measured distances and what they do to the metrics). Gradients stay scalar.

`TUNER_SIMD=0` turns the lanes off (the scalar batch of `CompiledModel.summaries`); so do a CPU
without AVX2/FMA, `TUNER_MARCH` without them, no compiler, or a step using a function libmvec
lacks.
"""

from __future__ import annotations

import ctypes
import functools
import logging
import math
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Protocol

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from models.metrics import ACCUMULATORS, SUMMARY, summary_finish
from tuner.compile import (
    KeyLocks,
    cached_library,
    compile_library,
    compiler,
    record_library,
    simd_cpu,
)
from tuner.steps import NOISE_ROW, ModelKey, accumulating, loop_start

log = logging.getLogger(__name__)


class RolloutInputs(Protocol):
    """What a lane reads of a scenario's inputs (`tuner.rollout.Inputs`): p, cols, lim as
    column-major arrays."""

    @property
    def arrays(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]: ...

# Rollouts per group: 4, one AVX2 vector of doubles (`TUNER_LANES=8`: two vectors per step
# instruction stream; measured no faster, the step's spills double).
LANES = 8 if os.environ.get("TUNER_LANES") == "8" else 4
CHECK_EVERY = 64  # samples between the divergence checks of the lanes
LANE_FLAGS = ("-fopenmp-simd", "-fno-trapping-math")
MVEC = "libmvec.so.1"

# C for the SX operations: unary and binary, `{0}`/`{1}` the operands (C99 / CasADi semantics:
# fmin/fmax as glibc's minsd/maxsd with NaN operands ignored, comparisons 1.0 or 0.0).
_UNARY_C = {
    ca.OP_ASSIGN: "{0}", ca.OP_NEG: "(-{0})", ca.OP_SQ: "({0}*{0})", ca.OP_TWICE: "(2.*{0})",
    ca.OP_INV: "(1./{0})", ca.OP_SQRT: "sqrt({0})", ca.OP_FABS: "fabs({0})", ca.OP_FLOOR: "floor({0})",
    ca.OP_CEIL: "ceil({0})", ca.OP_SIGN: "({0}<0 ? -1. : ({0}>0 ? 1. : {0}))", ca.OP_NOT: "({0}==0 ? 1. : 0.)",
}
_MATH_UNARY = {
    ca.OP_EXP: "exp", ca.OP_LOG: "log", ca.OP_SIN: "sin", ca.OP_COS: "cos", ca.OP_TAN: "tan",
    ca.OP_TANH: "tanh", ca.OP_LOG1P: "log1p", ca.OP_EXPM1: "expm1", ca.OP_SINH: "sinh", ca.OP_COSH: "cosh",
    ca.OP_ATAN: "atan", ca.OP_ASIN: "asin", ca.OP_ACOS: "acos", ca.OP_ERF: "erf",
}
_BINARY_C = {
    ca.OP_ADD: "({0}+{1})", ca.OP_SUB: "({0}-{1})", ca.OP_MUL: "({0}*{1})", ca.OP_DIV: "({0}/{1})",
    ca.OP_FMIN: "({0}!={0} ? {1} : ({1}!={1} ? {0} : ({0}<{1} ? {0} : {1})))",
    ca.OP_FMAX: "({0}!={0} ? {1} : ({1}!={1} ? {0} : ({0}>{1} ? {0} : {1})))",
    ca.OP_LT: "({0}<{1} ? 1. : 0.)", ca.OP_LE: "({0}<={1} ? 1. : 0.)", ca.OP_EQ: "({0}=={1} ? 1. : 0.)",
    ca.OP_NE: "({0}!={1} ? 1. : 0.)", ca.OP_IF_ELSE_ZERO: "({0}!=0 ? {1} : 0.)",
    ca.OP_AND: "(({0}!=0 && {1}!=0) ? 1. : 0.)", ca.OP_OR: "(({0}!=0 || {1}!=0) ? 1. : 0.)",
}
_MATH_BINARY = {ca.OP_POW: "pow", ca.OP_CONSTPOW: "pow", ca.OP_ATAN2: "atan2"}


# Wrappers keeping libmvec on its fast path: its `exp` falls back to scalar calls for every
# vector holding an argument outside about [-708, 708] (20x slower; friction's
# exp(-(v/vs)^2) underflows whenever |v| > 27 vs). Arguments beyond +-704 are shifted by 64 into
# that range and the result scaled by exp(-+64) (one more rounding: within 2 ULP of glibc's scalar
# `exp`, measured over [-800, 800]); below -770 the result is 0, above 770 inf, as `exp`'s, with
# no multiplication that underflows (a denormal result costs a microcode assist, ~150 cycles).
# The argument is limited by a multiplication, not a select: gcc turns `exp(c ? k : a)` into
# `c ? exp(k) : exp(a)` and would call `exp` on the unlimited `a`.
_WRAPPERS = {
    "exp": """static inline double lane_exp(double x) {
  const double lo = x < -704.0 ? 64.0 : 0.0, hi = x > 704.0 ? 64.0 : 0.0;
  const double keep = x >= -770.0 && x <= 770.0 ? 1.0 : 0.0;
  const double a = ((x + lo) - hi) * keep;
  double s = x < -704.0 && x >= -770.0 ? 1.603810890548638e-28 : 1.0, r;
  s = x > 704.0 && x <= 770.0 ? 6.235149080811617e+27 : s;
  r = exp(a) * s;
  r = x < -770.0 ? 0.0 : r;
  return x > 770.0 ? HUGE_VAL : r;
}
""",
}


class Unsupported(Exception):
    """The function uses an operation the lane code generator does not write."""


def simd_enabled() -> bool:
    """Lanes are used unless `TUNER_SIMD=0`, and only on a CPU with AVX2 and FMA whose code is
    compiled for them (`tuner.compile.simd_cpu`), with a C compiler and glibc's libmvec."""
    return os.environ.get("TUNER_SIMD", "1") != "0" and compiler() is not None and simd_cpu() and bool(_mvec())


@functools.lru_cache(maxsize=1)
def _mvec() -> frozenset[str]:
    """The AVX2 (`_ZGVdN4`) double-precision functions this glibc's libmvec has."""
    try:
        lib = ctypes.CDLL(MVEC)
    except OSError:
        return frozenset()
    names = {*_MATH_UNARY.values(), *_MATH_BINARY.values()}
    out = set()
    for name in names:
        arity = "v" if name not in _MATH_BINARY.values() else "vv"
        if hasattr(lib, f"_ZGVdN4{arity}_{name}"):
            out.add(name)
    return frozenset(out)


def _const(x: float) -> str:
    if math.isnan(x):
        return "NAN"
    if math.isinf(x):
        return "INFINITY" if x > 0 else "(-INFINITY)"
    return repr(float(x))


def c_statements(
    f: ca.Function, read: Sequence[str], write: Sequence[str], math_used: set[str], vector: bool = False
) -> list[str]:
    """C statements evaluating the SX function `f`, one per instruction (fresh `const double`
    per result): input j's nonzero i is the C expression `read[j].format(i)`, output j's nonzero
    i is assigned to `write[j].format(i)`. The math functions called are added to `math_used`;
    `vector`: code of the lane loop (math functions through their `_WRAPPERS`)."""
    lines = []
    producer: dict[int, int] = {}  # work slot -> the instruction that last wrote it
    for k in range(f.n_instructions()):
        op, i, o = f.instruction_id(k), f.instruction_input(k), f.instruction_output(k)
        v = f"v{k}"
        if op == ca.OP_INPUT:
            expr = read[i[0]].format(i[1])
        elif op == ca.OP_CONST:
            expr = _const(f.instruction_constant(k))
        elif op == ca.OP_OUTPUT:
            lines.append(f"{write[o[0]].format(o[1])} = v{producer[i[0]]};")
            continue
        elif op in _UNARY_C:
            expr = _UNARY_C[op].format(f"v{producer[i[0]]}")
        elif op in _MATH_UNARY:
            name = _MATH_UNARY[op]
            math_used.add(name)
            expr = f"{'lane_' if vector and name in _WRAPPERS else ''}{name}(v{producer[i[0]]})"
        elif op in _BINARY_C:
            expr = _BINARY_C[op].format(f"v{producer[i[0]]}", f"v{producer[i[1]]}")
        elif op in _MATH_BINARY:
            name = _MATH_BINARY[op]
            math_used.add(name)
            expr = f"{name}(v{producer[i[0]]}, v{producer[i[1]]})"
        else:
            raise Unsupported(f"{f.name()}: operation {op}")
        lines.append(f"const double {v} = {expr};")
        producer[o[0]] = k
    return lines


def _functions(key: ModelKey) -> tuple[ca.Function, ca.Function, ca.Function, int]:
    """(setup, step, finish, index of the checksum in the loop state) of a structure, all SX:

    setup(g, p, lim, noise0) -> (Xa0, da), step(Xa, col, da) -> Xa_next, finish(Xa) -> summary."""
    from tuner.steps import build_step

    st = build_step(key)
    ng, np_ = st.pre.size1_in(0), st.pre.size1_in(1)
    g, p, lim, noise0 = ca.SX.sym("g", ng), ca.SX.sym("p", np_), ca.SX.sym("lim", 2), ca.SX.sym("noise0")
    Xa0, da = loop_start(st.init(g, p, noise0), st.pre(g, p), p, lim)
    setup = ca.Function("setup", [g, p, lim, noise0], [Xa0, da])
    acc_step = accumulating(st.fast, key.outputs)
    Xa, col, dsym = (ca.SX.sym(n, acc_step.size1_in(j)) for j, n in enumerate(("Xa", "col", "da")))
    step = ca.Function("step", [Xa, col, dsym], [acc_step(Xa, col, dsym)[0]])
    nx = st.fast.size1_in(0)
    finish = ca.Function("finish", [Xa], [summary_finish(ca.vertsplit(Xa[nx:]))])
    return setup, step, finish, nx + ACCUMULATORS.index("checksum")


_DRIVER = r"""
#define L {lanes}
#define NG {ng}
#define NP {np}
#define NXA {nxa}
#define ND {nd}
#define NCOL {ncol}
#define NS {ns}
#define ICHK {ichk}
#define CHECK {check}

__attribute__((noinline)) static void setup_one(const double* g, const double* p, const double* lim, double noise0,
                                                double* Xa0, double* da) {{
{setup}
}}

__attribute__((noinline)) static void finish_one(const double* Xa, double* s) {{
{finish}
}}

static inline void step_lanes(const double* restrict X, const double* restrict C, const double* restrict D,
                              double* restrict Y) {{
#pragma omp simd
  for (long l = 0; l < L; ++l) {{
{step}
  }}
}}

/* n samples of L lanes; lane l reads g[l] (NG), p[l] (NP), cols[l] (NCOL x n, column-major),
   lim[l] (2) and writes out[l] (NS); lanes with l >= active are padding (masked from the start).
   Returns the number of samples run (< n when every lane diverged). */
long long lanes_summary(long long n, long long active, const double* const* g, const double* const* p,
                        const double* const* cols, const double* const* lim, double* const* out) {{
  double xa[2][NXA * L] __attribute__((aligned(64)));
  double frozen[NXA * L] __attribute__((aligned(64)));
  double start[NXA * L] __attribute__((aligned(64)));
  double da[ND * L] __attribute__((aligned(64)));
  double col[NCOL * L] __attribute__((aligned(64)));
  double one[NXA > ND ? NXA : ND], two[ND];
  int dead[L];
  long long k = 0, i, l, j;
  int cur = 0;
  for (l = 0; l < L; ++l) {{
    setup_one(g[l], p[l], lim[l], cols[l][{noise_row}], one, two);
    for (i = 0; i < NXA; ++i) xa[0][i * L + l] = start[i * L + l] = one[i];
    for (i = 0; i < ND; ++i) da[i * L + l] = two[i];
    dead[l] = l >= active;
  }}
  while (k < n) {{
    long long stop = k + CHECK < n ? k + CHECK : n;
    for (; k < stop; ++k) {{
      for (j = 0; j < NCOL; ++j)
        for (l = 0; l < L; ++l) col[j * L + l] = cols[l][k * NCOL + j];
      step_lanes(xa[cur], col, da, xa[1 - cur]);
      cur = 1 - cur;
    }}
    int alive = 0;
    for (l = 0; l < L; ++l) {{
      if (!dead[l] && !isfinite(xa[cur][ICHK * L + l])) {{
        dead[l] = 1;
        for (i = 0; i < NXA; ++i) frozen[i * L + l] = xa[cur][i * L + l];
      }}
      /* a masked lane runs on from its start (NaN or inf arguments would send the vector math
         of the whole vector to its slow scalar path); its results are not used */
      if (dead[l] && !isfinite(xa[cur][ICHK * L + l]))
        for (i = 0; i < NXA; ++i) xa[cur][i * L + l] = start[i * L + l];
      alive += !dead[l];
    }}
    if (!alive) break;
  }}
  for (l = 0; l < active; ++l) {{
    const double* src = dead[l] ? frozen : xa[cur];
    for (i = 0; i < NXA; ++i) one[i] = src[i * L + l];
    finish_one(one, out[l]);
  }}
  return k;
}}
"""


def lane_source(key: ModelKey, lanes: int = LANES) -> str:
    """The C of `lanes_summary` for a structure (raises `Unsupported` for an operation or a
    math function without a libmvec AVX2 variant)."""
    setup, step, finish, ichk = _functions(key)
    used: set[str] = set()

    def body(lines: list[str], indent: str) -> str:
        return "\n".join(indent + line for line in lines)

    setup_c = c_statements(setup, ["g[{}]", "p[{}]", "lim[{}]", "noise0"], ["Xa0[{}]", "da[{}]"], set())
    finish_c = c_statements(finish, ["Xa[{}]"], ["s[{}]"], set())
    lane = "[{}*L+l]"
    step_c = c_statements(step, ["X" + lane, "C" + lane, "D" + lane], ["Y" + lane], used, vector=True)
    missing = used - _mvec()
    if missing:
        raise Unsupported(f"no libmvec AVX2 variant of {sorted(missing)}")
    decl = "".join(
        f"#pragma omp declare simd notinbranch\nextern double {name}(double{', double' if name in _MATH_BINARY.values() else ''});\n"
        for name in sorted(used)
    )
    head = "#include <math.h>\n" + decl + "".join(_WRAPPERS[name] for name in sorted(used) if name in _WRAPPERS)
    return head + _DRIVER.format(
        lanes=lanes, ng=setup.size1_in(0), np=setup.size1_in(1), nxa=step.size1_in(0), nd=step.size1_in(2),
        ncol=step.size1_in(1), ns=finish.size1_out(0), ichk=ichk, check=CHECK_EVERY,
        noise_row=NOISE_ROW,
        setup=body(setup_c, "  "), finish=body(finish_c, "  "), step=body(step_c, "    "),
    )


_PTRS = ctypes.c_void_p * LANES


class LaneModel:
    """`lanes_summary` of one structure's library through ctypes (the GIL is released while it runs)."""

    def __init__(self, key: ModelKey, lib: Path) -> None:
        self.key, self.library = key, lib
        self._dll = ctypes.CDLL(str(lib))
        self._f = self._dll.lanes_summary
        self._f.restype = ctypes.c_longlong
        self._f.argtypes = [ctypes.c_longlong, ctypes.c_longlong] + [ctypes.c_void_p] * 5
        self.n = key.n_samples + 1

    def group(self, g: Sequence[NDArray[np.float64]], inputs: Sequence[RolloutInputs], out: NDArray[np.float64]) -> int:
        """At most `LANES` rollouts: lane l is (g[l], inputs[l]); their
        summaries into the rows of `out` (len(g) x len(SUMMARY), C order). Returns the samples
        run (fewer than N+1 when every lane diverged)."""
        m = len(g)
        assert 0 < m <= LANES and len(inputs) == m
        keep = [np.ascontiguousarray(x, dtype=np.float64) for x in g]
        gp, pp, cp, lp, op = _PTRS(), _PTRS(), _PTRS(), _PTRS(), _PTRS()
        scratch = np.empty((LANES, len(SUMMARY)))
        for lane in range(LANES):
            s = min(lane, m - 1)
            p, cols, lim = inputs[s].arrays
            assert cols.flags.f_contiguous and cols.shape[1] == self.n
            gp[lane], pp[lane], cp[lane], lp[lane] = keep[s].ctypes.data, p.ctypes.data, cols.ctypes.data, lim.ctypes.data
            op[lane] = out[lane].ctypes.data if lane < m else scratch[lane].ctypes.data
        return int(self._f(self.n, m, gp, pp, cp, lp, op))

    def summaries(self, G: NDArray[np.float64], inputs: Sequence[RolloutInputs], threads: int = 2) -> NDArray[np.float64]:
        """Summaries (len(SUMMARY) x B) of the pairs (G[:, b], inputs[b]) (`lane_summaries`)."""
        return lane_summaries([(self, G[:, b], inputs[b]) for b in range(G.shape[1])], threads).T.copy()


_POOL = ThreadPoolExecutor(2, thread_name_prefix="lanes")


def lane_summaries(items: Sequence[tuple[LaneModel, NDArray[np.float64], RolloutInputs]], threads: int = 2) -> NDArray[np.float64]:
    """Summaries (len(items) x len(SUMMARY)) of rollouts `(model, g, inputs)`: consecutive items
    of one model share a vector (`LANES` at a time; order the items so that they do), the groups
    run on `threads` threads (at most 2) that take the next group as they finish one. A lane's
    result does not depend on the other lanes of its group."""
    n = len(items)
    out = np.empty((n, len(SUMMARY)))
    groups, a = [], 0
    while a < n:
        z = a + 1
        while z < n and z - a < LANES and items[z][0] is items[a][0]:
            z += 1
        groups.append((a, z))
        a = z
    todo = iter(groups)  # shared: next() on it is atomic under the GIL

    def run() -> None:
        for a, z in todo:
            part = items[a:z]
            part[0][0].group([g for _, g, _ in part], [i for _, _, i in part], out[a:z])

    n_threads = max(1, min(threads, 2, len(groups)))
    if n_threads == 1:
        run()
    else:
        for job in [_POOL.submit(run) for _ in range(n_threads)]:
            job.result()
    return out


@functools.lru_cache(maxsize=32)
def _built(key: ModelKey) -> LaneModel | None:
    name, structure = f"lanes_{key.controller}", f"{key!r} L={LANES}"
    lib = cached_library(name, structure)
    if lib is None:
        try:
            source = lane_source(key)
        except Unsupported as exc:
            log.info("no SIMD lanes for %s: %s", key, exc)
            return None
        lib = compile_library(name, [], LANE_FLAGS, source, libs=("-lmvec",))
        if lib is None:
            return None
        record_library(name, structure, lib)
    return LaneModel(key, lib)


def lane_model(key: ModelKey) -> LaneModel | None:
    """The lane rollout of a structure (generated and compiled once, cached on disk), or None
    when lanes are off here (`simd_enabled`) or the step cannot run in lanes."""
    if not simd_enabled():
        return None
    with _BUILDING(key):  # one build per structure; other structures build beside it (`tuner.rollout.build_models`)
        return _built(key)


_BUILDING = KeyLocks()


# Argument ranges of the ULP probe (`vector_math_ulps`): each function over what the models feed
# it and beyond (exp: its whole finite range, with the shifted arguments of `_WRAPPERS`).
ULP_RANGES = {
    "cos": (-10.0, 10.0), "sin": (-10.0, 10.0), "exp": (-800.0, 800.0), "tanh": (-25.0, 25.0),
    "log1p": (-0.999, 20.0), "log": (1e-6, 1e6), "expm1": (-40.0, 40.0),
}


def vector_math_ulps(n: int = 1 << 20) -> dict[str, dict[str, float]]:
    """How far the lanes' vector math is from glibc's scalar functions: for each function of
    `ULP_RANGES` that libmvec has, `n` points spread over its range, evaluated by the lane code
    (`omp simd` loop, the same declarations and wrappers) and by the scalar `libm` call ->
    {"max_ulp", "mean_ulp", "differ" (fraction of points not bit-identical)}."""
    names = [f for f in ULP_RANGES if f in _mvec()]
    decl = "".join(f"#pragma omp declare simd notinbranch\nextern double {f}(double);\n" for f in names)
    wrap = "".join(_WRAPPERS.get(f, "") for f in names)
    body = "".join(
        f"""void vec_{f}(const double* restrict x, double* restrict y, long n) {{
#pragma omp simd
  for (long i = 0; i < n; ++i) y[i] = {'lane_' if f in _WRAPPERS else ''}{f}(x[i]);
}}
__attribute__((optimize("no-tree-vectorize"))) void sc_{f}(const double* x, double* y, long n) {{
  for (long i = 0; i < n; ++i) y[i] = {f}(x[i]);
}}
"""
        for f in names
    )
    lib = compile_library("lanes_ulp", [], LANE_FLAGS, "#include <math.h>\n" + decl + wrap + body, libs=("-lmvec",))
    if lib is None:
        return {}
    dll = ctypes.CDLL(str(lib))
    out = {}
    for f in names:
        lo, hi = ULP_RANGES[f]
        x = np.linspace(lo, hi, n)
        y_vec, y_sc = np.empty(n), np.empty(n)
        for fn, y in ((f"vec_{f}", y_vec), (f"sc_{f}", y_sc)):
            getattr(dll, fn)(ctypes.c_void_p(x.ctypes.data), ctypes.c_void_p(y.ctypes.data), ctypes.c_long(n))
        ulps = ulp_distance(y_vec, y_sc)
        out[f] = {"max_ulp": float(ulps.max()), "mean_ulp": float(ulps.mean()), "differ": float(np.mean(ulps > 0))}
    return out


def ulp_distance(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Units in the last place between a and b elementwise (0 where both are the same NaN or
    inf; adjacent doubles are 1 apart, +0 and -0 are 0 apart)."""
    ia, ib = (np.ascontiguousarray(v, dtype=np.float64).view(np.int64) for v in (a, b))
    # doubles as a monotone integer line: negative values mirrored below zero (-0 onto +0)
    oa = np.where(ia < 0, np.int64(-0x8000000000000000) - ia, ia)
    ob = np.where(ib < 0, np.int64(-0x8000000000000000) - ib, ib)
    with np.errstate(over="ignore"):
        d = np.abs(oa - ob).astype(np.float64)  # exact below 2^53 ulps
    same = (a == b) | (np.isnan(a) & np.isnan(b))
    return np.where(same, 0.0, d)
