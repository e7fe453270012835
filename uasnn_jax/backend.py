"""Everything this project does because of XLA:CPU, in one place.

The closed loop is small arithmetic on many short arrays, which XLA:CPU runs best when it fuses a
whole loop into one kernel. Two kinds of thing follow, both named here and nowhere else:

**Flags** (``configure_cpu``), set in ``XLA_FLAGS`` before JAX starts its backend:

- ``DEVICE_COUNT``: one host device per core, so a batch split over ``jax.devices()`` uses every
  core (one CPU device runs the loop on one core).
- ``LOOP_FUSION``: multi-output fusion, and every ``while`` loop whose buffers total under 10⁷ bytes
  compiled as one kernel (XLA's default threshold of 1024 bytes takes none of the rollout's loops):
  a step is a few dozen small kernels per RK4 stage whose calls cost more than their arithmetic. The
  bound takes a block of ``sim.batch.BLOCK_SCENARIOS`` distinct scenarios with its chunk of tabulated
  time signals (a few MB); under 10⁶ bytes only a batch that shares its signals fitted.
- ``NO_YNN_REDUCE``: the step's small component sums (``physics.linalg``) stay in XLA's own fused
  loops instead of each being handed to a YNNPACK kernel that costs more than the sum.
- ``COLLECTIVE_WAIT``: a device waits at a collective for as long as the others need; XLA:CPU's
  default aborts the process after a minute, which a split gradient whose one share is sub-stepped
  can reach.

**Compiler options** of one program:

- ``UNOPTIMISED``: XLA's backend optimisation level 0, for a program the user waits to compile rather
  than to run: the start linearisation of ``sim.checks`` (once, on a few rows, before a rollout) and a
  one-off rollout (``simulate(..., optimise=False)``, the CLI's ``simulate``). Level 0 halves the
  compilation; a 100 s rollout then runs a few tenths of a second instead of a few hundredths.

**In-graph helpers**, which the core calls instead of carrying the trick inline. On any other
backend each reduces to the plain operation:

- ``outside_small_loop_kernels(counter)``: keep a loop (and every loop around it) out of the
  small-loop kernels, where the reverse-mode step's batch-wide loops run slower than op by op.
- ``select_column(whole, part, hit)``: put one gathered scenario back into its batch by a select,
  never a scatter (XLA:CPU's fusion emitter mis-compiles a scatter inside a ``cond`` with
  multi-output fusion on).
- ``small_inverse(A)``: the inverses and determinants of a batch of small matrices by Gauss–Jordan
  elimination with partial pivoting, as array arithmetic. XLA:CPU's LAPACK calls (``getrf``, behind
  ``jnp.linalg.inv``, ``solve`` and ``det``) split their batch over the same thread pool that runs the
  program's independent operations; two such calls running at once on a two-thread pool each wait for
  work the other's thread holds, and the program never finishes (the falsifier's budget projection,
  margins at several step lengths beside the margin's gradient, hung so).
- ``sin_cos(x)`` and ``log(x)``: XLA:CPU evaluates float64 sines, cosines and logarithms by calling
  libm once per element (its float32 ones, and float64 ``exp``, are vectorised inline); these are
  fdlibm's kernels written as array arithmetic, so XLA vectorises them along the batch, with the
  derivatives of the functions they stand for.

The measurements behind each choice are on one page, docs/performance.md.
"""

from __future__ import annotations

import math
import os
import warnings

import jax
import jax.numpy as jnp

DEVICE_COUNT = "--xla_force_host_platform_device_count"
SMALL_WHILE_LOOP = "xla_cpu_small_while_loop_byte_threshold=10000000"
LOOP_FUSION = "--xla_backend_extra_options=xla_cpu_use_multi_output_fusion=true," + SMALL_WHILE_LOOP
NO_YNN_REDUCE = "--xla_cpu_experimental_ynn_fusion_type=-reduce"
COLLECTIVE_WAIT = ("--xla_cpu_collective_call_warn_stuck_timeout_seconds=3600",
                   "--xla_cpu_collective_call_terminate_timeout_seconds=604800")
# jaxlib versions from which XLA knows a flag (an unknown flag stops XLA, so older versions go without it)
NEWER_FLAGS_SINCE = (0, 10, 2)
OPT_OUT_ENV = "UASNN_NO_XLA_FLAGS"  # set to 1: the package never touches XLA_FLAGS
UNOPTIMISED = {"xla_backend_optimization_level": 0}  # jax.jit(..., compiler_options=UNOPTIMISED)


def _jaxlib_version() -> tuple:
    """jaxlib's version as a tuple; importing jaxlib does not start the backend."""
    import jaxlib

    return tuple(int(p) for p in jaxlib.__version__.split(".")[:3] if p.isdigit())


def recommended_flags(devices=None, loop_fusion=True) -> list:
    """The XLA flags ``configure_cpu`` adds: ``devices`` host devices (default one per core) and the
    options above that this jaxlib knows."""
    n = devices if devices is not None else (os.cpu_count() or 1)
    flags = [f"{DEVICE_COUNT}={int(n)}"]
    if loop_fusion:
        flags.append(LOOP_FUSION)
    if _jaxlib_version() >= NEWER_FLAGS_SINCE:
        flags.append(NO_YNN_REDUCE)
        flags.extend(COLLECTIVE_WAIT)
    return flags


def backend_started() -> bool:
    from jax._src import xla_bridge

    return xla_bridge.backends_are_initialized()


def configure_cpu(devices=None, loop_fusion=True, warn=True) -> str:
    """Add the recommended XLA:CPU flags to ``XLA_FLAGS``, keeping every flag the user set; returns
    the resulting ``XLA_FLAGS``. ``import uasnn_jax`` calls it (unless ``UASNN_NO_XLA_FLAGS=1``), so
    the default path is the configured one. Once JAX's backend has started it changes nothing and,
    with ``warn``, says so once, naming the fix. The flags are harmless on a GPU (the device count
    and the CPU options are ignored there)."""
    if backend_started():
        if warn and not _flags_in_force():
            warnings.warn("uasnn_jax: JAX's backend started before uasnn_jax could set its XLA:CPU flags, so "
                          "rollouts run on one core with XLA's default fusion; import uasnn_jax (or call "
                          "uasnn_jax.configure_cpu()) before creating any JAX array", stacklevel=2)
        return os.environ.get("XLA_FLAGS", "")
    current = os.environ.get("XLA_FLAGS", "").split()
    for flag in recommended_flags(devices, loop_fusion):
        key = "xla_cpu_use_multi_output_fusion" if flag == LOOP_FUSION else flag.split("=")[0]
        if not any(key in f for f in current):
            current.append(flag)
    os.environ["XLA_FLAGS"] = " ".join(current)
    return os.environ["XLA_FLAGS"]


def _flags_in_force() -> bool:
    return DEVICE_COUNT in os.environ.get("XLA_FLAGS", "")


def configure_at_import():
    """What ``import uasnn_jax`` does: ``configure_cpu`` unless the user opted out."""
    if os.environ.get(OPT_OUT_ENV, "") not in ("", "0"):
        return
    configure_cpu(warn=True)


def _on_cpu() -> bool:
    return jax.default_backend() == "cpu"


def outside_small_loop_kernels(counter):
    """``counter`` passed through a sort of two elements, on CPU: XLA:CPU never compiles a loop that
    holds a sort, nor any loop around it, as one small-loop kernel (``SMALL_WHILE_LOOP``). The
    reverse-mode step's loops over the whole batch call it: as such kernels the tuning gradient runs
    several times slower (docs/performance.md). ``counter`` must be a loop's traced counter: XLA folds
    the sort of a constant away. Elsewhere the identity."""
    if not _on_cpu():
        return counter
    return jnp.sort(jnp.stack([counter, counter]))[0]


def select_column(whole, part, hit):
    """``whole`` with the batch column(s) ``hit`` (bool, the batch's shape) taken from ``part``, leaf
    by leaf (``part`` holds one gathered scenario, broadcast along the batch): a select, not a scatter,
    since XLA:CPU mis-compiles a scatter inside a ``cond`` with multi-output fusion on. The argument
    order is ``sim.stepping.each_stiff``'s merge."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(hit, b, a), whole, part)


def small_inverse(A):
    """(A⁻¹, det A) of matrices A (..., m, m), m small and static. On CPU: Gauss–Jordan elimination
    with partial pivoting, unrolled over the m columns, every step a select and a rank-one update (no
    LAPACK call: see the module's note); a zero pivot is replaced by 1, so a singular A gives a finite
    garbage inverse beside det = 0 (the caller tests the determinant). Elsewhere ``jnp.linalg``."""
    if not _on_cpu():
        return jnp.linalg.inv(A), jnp.linalg.det(A)
    m = A.shape[-1]
    rows = jnp.arange(m)
    M = jnp.concatenate([A, jnp.broadcast_to(jnp.eye(m, dtype=A.dtype), A.shape)], axis=-1)  # (..., m, 2m)
    det = jnp.ones(A.shape[:-2], A.dtype)
    for j in range(m):
        below = jnp.where(rows >= j, jnp.abs(M[..., :, j]), -1.0)
        p = jnp.argmax(below, axis=-1)  # the pivot row, among rows j..m−1
        at_p = rows == p[..., None]  # (..., m)
        row_p = jnp.sum(jnp.where(at_p[..., None], M, 0.0), axis=-2)
        row_j = M[..., j, :]
        M = jnp.where((rows == j)[:, None], row_p[..., None, :], jnp.where(at_p[..., None], row_j[..., None, :], M))
        pivot = M[..., j, j]
        det = det * jnp.where(p == j, 1.0, -1.0) * pivot
        row = M[..., j, :] / jnp.where(pivot == 0, 1.0, pivot)[..., None]
        M = jnp.where((rows == j)[:, None], row[..., None, :], M - M[..., :, j, None] * row[..., None, :])
    return M[..., m:], det


# fdlibm (Sun Microsystems, 1993): k_sin.c, k_cos.c, the medium case of e_rem_pio2.c, e_log.c
_SIN = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
        2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)
_COS = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
        -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)
_INV_PIO2 = 6.36619772367581382433e-01
_PIO2_1 = 1.57079632673412561417e+00  # the first 33 bits of π/2: n π/2 is exact for |n| < 2²⁰
_PIO2_1T = 6.07710050650619224932e-11  # π/2 − _PIO2_1
REDUCTION_LIMIT = 2.0**19 * math.pi  # |x| below it: the reduction is exact to ≈ 2⁻⁸⁵, the result within 1 ulp
_LOG = (6.666666666666735130e-01, 3.999999999940941908e-01, 2.857142874366239149e-01, 2.222219843214978396e-01,
        1.818357216161805012e-01, 1.531383769920937332e-01, 1.479819860511658591e-01)
_LN2_HI, _LN2_LO = 6.93147180369123816490e-01, 1.90821492927058770002e-10


def _vectorised(x) -> bool:
    return _on_cpu() and jnp.result_type(x) == jnp.float64


def _horner(z, coefficients):
    acc = coefficients[-1]
    for c in coefficients[-2::-1]:
        acc = c + z * acc
    return acc


def _sin_cos_kernels(x):
    """fdlibm's sin and cos: x = n π/2 + r (Cody–Waite, two parts), |r| ≤ π/4, the kernels' polynomials
    on r, the quadrant n mod 4."""
    n = jnp.round(x * _INV_PIO2)
    r = (x - n * _PIO2_1) - n * _PIO2_1T
    z = r * r
    s = r + (r * z) * (_SIN[0] + z * _horner(z, _SIN[1:]))
    hz = 0.5 * z
    w = 1.0 - hz
    c = w + (((1.0 - w) - hz) + z * (z * _horner(z, _COS)))
    q = n.astype(jnp.int32) & 3
    sin = jnp.where(q == 0, s, jnp.where(q == 1, c, jnp.where(q == 2, -s, -c)))
    cos = jnp.where(q == 0, c, jnp.where(q == 1, -s, jnp.where(q == 2, -c, s)))
    return sin, cos


@jax.custom_jvp
def _sin_cos(x):
    # beyond the exact reduction, x is first reduced by whole turns in float64 (an absolute error of
    # about ulp(x)); inf and NaN give NaN, as libm's
    big = jnp.abs(x) >= REDUCTION_LIMIT
    turns = jnp.round(x * (0.5 / math.pi))
    return _sin_cos_kernels(jnp.where(big, x - turns * (2.0 * math.pi), x))


@_sin_cos.defjvp
def _sin_cos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = _sin_cos(x)
    return (s, c), (c * dx, -s * dx)


def sin_cos(x):
    """(sin x, cos x): fdlibm's kernels as array arithmetic for float64 on CPU (within 1 ulp of libm for
    |x| < ``REDUCTION_LIMIT``), ``jnp.sin``/``jnp.cos`` elsewhere."""
    if not _vectorised(x):
        return jnp.sin(x), jnp.cos(x)
    return _sin_cos(x)


@jax.custom_jvp
def _log(x):
    """fdlibm's log: x = 2ᵏ (1 + f) with 1 + f in [√2/2, √2) from the bits, s = f/(2 + f), the
    polynomial in s². Within 1 ulp of libm for positive normal x; 0 → −inf, x < 0 or NaN → NaN,
    inf → inf (subnormal inputs are zero on XLA:CPU)."""
    bits = jax.lax.bitcast_convert_type(x, jnp.int64)
    high = bits >> 32
    k = (high >> 20) - 1023
    high = high & 0x000FFFFF
    i = (high + 0x95F64) & 0x100000
    k = k + (i >> 20)
    m = jax.lax.bitcast_convert_type(((high | (i ^ 0x3FF00000)) << 32) | (bits & 0xFFFFFFFF), jnp.float64)
    f = m - 1.0
    s = f / (2.0 + f)
    z = s * s
    w = z * z
    R = z * (_LOG[0] + w * (_LOG[2] + w * (_LOG[4] + w * _LOG[6]))) + w * (_LOG[1] + w * (_LOG[3] + w * _LOG[5]))
    hfsq = 0.5 * f * f
    dk = k.astype(jnp.float64)
    y = dk * _LN2_HI - ((hfsq - (s * (hfsq + R) + dk * _LN2_LO)) - f)
    y = jnp.where(x == 0, -jnp.inf, y)
    y = jnp.where((x < 0) | jnp.isnan(x), jnp.nan, y)
    return jnp.where(x == jnp.inf, jnp.inf, y)


@_log.defjvp
def _log_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return _log(x), dx / x


def log(x):
    """ln x: fdlibm's kernel as array arithmetic for float64 on CPU, ``jnp.log`` elsewhere."""
    if not _vectorised(x):
        return jnp.log(x)
    return _log(x)
