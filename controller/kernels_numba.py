"""The adaptive step's array work compiled with numba: the RBF features S(q) on a full
grid of five joints, W + G S^T (Eq. 23's rank-one update) and kappa = W S + b.

Each gives its numpy reference in `controller.kernels` bit for bit. The features and the
update repeat numpy's operations in the same order and grouping (no fastmath, no product
and sum contracted into one rounding; the exponentials are the C library's `exp`, which
numpy's float64 exp calls too on a CPU without AVX-512); kappa's dot products are summed
as OpenBLAS's dgemv sums them (below). `controller.kernels` decides whether these run,
and checks first that they agree. Importing this module imports numba and compiles the
functions (or loads them from numba's cache).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

_VECTOR = types.Array(types.float64, 1, "C", readonly=True)
_MATRIX = types.Array(types.float64, 2, "C", readonly=True)
_WEIGHTS = types.Array(types.float64, 3, "C", readonly=True)
_NEW_VECTOR = types.Array(types.float64, 1, "C")
_NEW_WEIGHTS = types.Array(types.float64, 3, "C")
_NEW_MATRIX = types.Array(types.float64, 2, "C")


@njit(_NEW_VECTOR(_VECTOR, _MATRIX, types.float64), cache=True)
def features(q_mm: np.ndarray, axes_mm: np.ndarray, scale: float) -> np.ndarray:
    """S(q), shape (p^5,), for five joints whose p centre coordinates are axes_mm's rows;
    scale = -1 / sigma^2.

    As numpy_features: e_j = exp((q_j - c)^2 scale), then the p^2 head e0 e1, the p^3
    tail e2 (e3 e4), and the p^5 product head x tail.
    """
    if q_mm.shape[0] != 5 or axes_mm.shape[0] != 5:
        raise ValueError("features: q must have five joints and the grid five axes")
    p = axes_mm.shape[1]
    factors = np.empty((5, p))
    for j in range(5):
        for a in range(p):
            distance = q_mm[j] - axes_mm[j, a]
            factors[j, a] = math.exp(distance * distance * scale)
    p2 = p * p
    head = np.empty(p2)
    last_two = np.empty(p2)
    for a in range(p):
        for b in range(p):
            head[a * p + b] = factors[0, a] * factors[1, b]
            last_two[a * p + b] = factors[3, a] * factors[4, b]
    p3 = p2 * p
    tail = np.empty(p3)
    for c in range(p):
        for t in range(p2):
            tail[c * p2 + t] = factors[2, c] * last_two[t]
    out = np.empty(p2 * p3)
    for h in range(p2):
        for t in range(p3):
            out[h * p3 + t] = head[h] * tail[t]
    return out


# ---- W + G S^T and kappa = W S + b in one pass ---------------------------------------
#
# numpy's kappa is OpenBLAS's dgemv on the (10, k) rows of W: its transposed kernel for
# Haswell and Zen (dgemv_t with the Haswell micro-kernel) takes the k elements in blocks
# of NBMAX; in a block, rows 0-7 four at a time, each row's dot in
# four lanes of fused multiply-adds (lanes j, j+4, ... summed as (l0 + l2) + (l1 + l3)),
# rows 8-9 in two lanes of a product and a sum (l0 + l1); then k mod 4 elements last.
# The functions below sum in that order, so that the update and the dot need one pass
# over W instead of three (controller.kernels checks the bits against numpy's).

NBMAX = 2048
_F64 = ir.DoubleType()
_I32 = ir.IntType(32)


def _row_pass(rows: int, lanes: int, fused: bool, update: bool) -> Any:
    """An intrinsic (out, w, s, g, r, k, lo, hi) -> the rows' sums: for rows r to
    r + rows - 1 of the flat (10 k) arrays and elements lo to hi (a multiple of lanes),
    (update) out = g_r s + w, and each row's dot of out (update) or w with s in `lanes`
    partial sums (fused: multiply-adds, else a product and a sum), summed as OpenBLAS
    does. Without update, out and g are not touched."""
    vector = ir.VectorType(_F64, lanes)

    @intrinsic
    def row_pass(typingctx: Any, out: Any, w: Any, s: Any, g: Any, r: Any, k: Any,
                 lo: Any, hi: Any) -> Any:
        signature = types.UniTuple(types.float64, rows)(out, w, s, g, r, k, lo, hi)

        def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
            out_p, w_p, s_p, g_p = (context.make_array(ty)(context, builder, value).data
                                    for ty, value in zip(sig.args[:4], args[:4],
                                                         strict=True))
            r, k, lo, hi = args[4:]

            def at_vector(pointer: Any, index: Any) -> Any:  # lanes doubles from index
                return builder.bitcast(builder.gep(pointer, [index]), vector.as_pointer())

            fma = cgutils.get_or_insert_function(
                builder.module, ir.FunctionType(vector, [vector] * 3),
                f"llvm.fma.v{lanes}f64")
            bases, factors, sums = [], [], []
            for row in range(rows):
                index = builder.add(r, r.type(row))
                bases.append(builder.mul(index, k))
                if update:
                    factor = builder.load(builder.gep(g_p, [index]))
                    splat = ir.Constant(vector, None)
                    for lane in range(lanes):
                        splat = builder.insert_element(splat, factor, _I32(lane))
                    factors.append(splat)
                sums.append(cgutils.alloca_once_value(builder, ir.Constant(vector, None)))
                builder.store(ir.Constant(vector, [0.0] * lanes), sums[-1])
            with cgutils.for_range_slice(builder, lo, hi, lo.type(lanes)) as (i, _):
                s_v = builder.load(at_vector(s_p, i), align=8)
                for row in range(rows):
                    at = builder.add(bases[row], i)
                    updated = builder.load(at_vector(w_p, at), align=8)
                    if update:
                        updated = builder.fadd(builder.fmul(factors[row], s_v), updated)
                        builder.store(updated, at_vector(out_p, at), align=8)
                    total = builder.load(sums[row])
                    total = (builder.call(fma, [updated, s_v, total]) if fused
                             else builder.fadd(total, builder.fmul(updated, s_v)))
                    builder.store(total, sums[row])
            results = []
            for row in range(rows):
                total = builder.load(sums[row])
                lane = [builder.extract_element(total, _I32(j)) for j in range(lanes)]
                results.append(builder.fadd(builder.fadd(lane[0], lane[2]),
                                            builder.fadd(lane[1], lane[3])) if lanes == 4
                               else builder.fadd(lane[0], lane[1]))
            return context.make_tuple(builder, sig.return_type, results)

        return signature, codegen

    return row_pass


_rows_4x4 = _row_pass(4, 4, fused=True, update=True)
_rows_4x2 = _row_pass(2, 2, fused=False, update=True)
_reads_4x4 = _row_pass(4, 4, fused=True, update=False)
_reads_4x2 = _row_pass(2, 2, fused=False, update=False)


@intrinsic
def _fma(typingctx: Any, a: Any, b: Any, c: Any) -> Any:
    """a b + c rounded once (the C library's fma)."""
    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        return builder.fma(*args)

    return types.float64(types.float64, types.float64, types.float64), codegen


@njit(cache=True)
def _sums(out: np.ndarray, w: np.ndarray, s: np.ndarray, g: np.ndarray, k: int,
          update: bool) -> np.ndarray:
    """The ten dots of (update: out = g_r s + w, written) or w's rows with s, as OpenBLAS's
    dgemv sums them: blocks of NBMAX elements, then the k mod 4 last ones."""
    sums = np.zeros(10)
    tail = k & 3
    remaining = k & -4
    last = (k & (NBMAX - 1)) - tail
    block = NBMAX
    lo = 0
    while block == NBMAX:
        remaining -= block
        if remaining < 0:
            if last == 0:
                break
            block = last
        for r in (0, 4):
            if update:
                s0, s1, s2, s3 = _rows_4x4(out, w, s, g, r, k, lo, lo + block)
            else:
                s0, s1, s2, s3 = _reads_4x4(out, w, s, g, r, k, lo, lo + block)
            sums[r] = sums[r] + s0 * 1.0
            sums[r + 1] = sums[r + 1] + s1 * 1.0
            sums[r + 2] = sums[r + 2] + s2 * 1.0
            sums[r + 3] = sums[r + 3] + s3 * 1.0
        if update:
            s8, s9 = _rows_4x2(out, w, s, g, 8, k, lo, lo + block)
        else:
            s8, s9 = _reads_4x2(out, w, s, g, 8, k, lo, lo + block)
        sums[8] = sums[8] + s8 * 1.0
        sums[9] = sums[9] + s9 * 1.0
        lo += block
    for r in range(10):
        base = r * k
        if update:
            for n in range(lo, k):
                out[base + n] = g[r] * s[n] + w[base + n]
        if tail == 0:
            continue
        a = out[base + lo:base + k] if update else w[base + lo:base + k]
        if tail == 1:
            sums[r] = _fma(a[0], s[lo], sums[r])
        else:
            partial = _fma(a[0], s[lo], a[1] * s[lo + 1])
            if tail == 3:
                partial = _fma(a[2], s[lo + 2], partial)
            sums[r] = sums[r] + partial
    return sums


_TRIPLE = types.UniTuple(types.float64, 3)
_PAIR = types.UniTuple(types.float64, 2)
_JACOBIAN_ROWS = types.UniTuple(types.UniTuple(types.float64, 5), 3)


@njit(types.Tuple((_NEW_WEIGHTS, _NEW_MATRIX, _NEW_MATRIX))(
    _VECTOR, _MATRIX, types.float64, _WEIGHTS, _MATRIX, _TRIPLE, _JACOBIAN_ROWS, _PAIR,
    types.float64, types.float64), cache=True)
def learned(q_mm: np.ndarray, axes_mm: np.ndarray, scale: float, weights: np.ndarray,
            bias: np.ndarray, tau_xyz_mN: tuple[float, float, float],
            jac_translation: tuple[tuple[float, ...], ...],
            thetadot_rad_s: tuple[float, float], step_s: float,
            gain_mm_per_mN_rad2: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(W + G S^T, b + G, kappa = (W + G S^T) S + b + G) for W (5, 2, k): numpy_learned.

    G = Delta b of Eq. 23 as update_law.weight_bias_update computes it: G_ji = p_j r_i,
    p_j = tau_x J_0j + tau_y J_1j + tau_z J_2j and r_i = (gain step) thetadot_i.
    """
    rows, columns, k = weights.shape
    if rows * columns != 10:
        raise ValueError("learned: W must be (5, 2, k)")
    s = features(q_mm, axes_mm, scale)
    step_gain = gain_mm_per_mN_rad2 * step_s
    rate_1 = step_gain * thetadot_rad_s[0]
    rate_2 = step_gain * thetadot_rad_s[1]
    tx, ty, tz = tau_xyz_mN
    j0, j1, j2 = jac_translation
    g = np.empty(10)
    for j in range(5):
        projected = tx * j0[j] + ty * j1[j] + tz * j2[j]
        g[2 * j] = projected * rate_1
        g[2 * j + 1] = projected * rate_2
    out = np.empty(10 * k)
    sums = _sums(out, weights.reshape(10 * k), s, g, k, True)
    new_bias = bias + g.reshape((rows, columns))
    return out.reshape((rows, columns, k)), new_bias, sums.reshape((rows, columns)) + new_bias


@njit(_NEW_MATRIX(_VECTOR, _MATRIX, types.float64, _WEIGHTS, _MATRIX), cache=True)
def kappa_at(q_mm: np.ndarray, axes_mm: np.ndarray, scale: float, weights: np.ndarray,
             bias: np.ndarray) -> np.ndarray:
    """kappa = W S(q) + b for W (5, 2, k): numpy_kappa_at, reading W once."""
    rows, columns, k = weights.shape
    if rows * columns != 10:
        raise ValueError("kappa_at: W must be (5, 2, k)")
    s = features(q_mm, axes_mm, scale)
    # update False: out (empty here) and g (s here) are not read.
    return _sums(np.empty(0), weights.reshape(10 * k), s, s, k,
                 False).reshape((rows, columns)) + bias
