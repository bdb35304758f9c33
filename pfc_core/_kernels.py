"""Compiled per-frame kernels for the fast loop (numba), with a pure-numpy fallback elsewhere.

The fast loop's step is a few dozen small array operations; with numpy each
costs about a microsecond of call overhead whatever its size, which at
N <= 64 is most of the frame. These kernels fuse the per-mode and
per-actuator work of one module's step into one compiled call. Each kernel
does exactly the arithmetic of the numpy code it replaces, in the same order
per element (``fastmath=False``: no reassociation, no FMA contraction), so
the two paths agree to rounding; only sums over many terms (mat-vec
products, the mean slopes) may group their terms differently.

Selection: :func:`enabled` is true when numba imports and the environment
variable ``PFC_NO_NUMBA`` is not set to a true value ("1", "true", "yes").
It is read when a fast-loop object (reconstructor, controller, DM chain,
loop) is *constructed*, so one process can build objects on either path
(the tests compare them). There is no other global switch.

Compilation: the kernels are compiled on first request (:func:`get`), with
explicit signatures (so a wrong argument type raises instead of silently
compiling a new specialisation inside a timed frame) and ``cache=True`` (the
machine code is kept in ``__pycache__`` and loaded in later processes in
milliseconds). Processes that must compile the same kernel at the same time
(the services of a system started without ``pfc up``, test workers in a
fresh checkout) take a file lock per kernel in numba's cache directory
first: one compiles, the others wait and then load its result from the
cache, instead of all compiling it. A kernel the cache already serves is
loaded without the lock. The objects request their kernels in their constructors;
:meth:`pfc_core.loop.FastLoop.warm_up` makes sure everything is built.

This module is pure numerics (no I/O); the kernels write into the buffers
they are given and allocate nothing.
"""

from __future__ import annotations

import hashlib
import os
import threading
from collections.abc import Iterable
from contextlib import contextmanager

import numpy as np

__all__ = ["enabled", "numba_available", "get", "entry", "warm_up", "KERNEL_NAMES", "LAYERED", "MAX_LAYERS",
           "TT_NONE", "TT_WOOFER", "TT_MIRROR"]

_TRUE = {"1", "true", "yes", "on"}

#: Tip/tilt routing codes of the fused front kernels (``tt_mode``; :data:`pfc_core.loop.TT_NONE` ...):
#: not managed (or stepped by the caller), integrator to the woofer, integrator to a tip/tilt mirror.
TT_NONE, TT_WOOFER, TT_MIRROR = 0, 1, 2
_lock = threading.Lock()
_compiled: dict[str, object] = {}
_numba = None  # the module once imported, False if it is not importable


def _import_numba():
    global _numba
    if _numba is None:
        try:
            import numba  # noqa: PLC0415 - imported lazily: ~0.3 s that only the fast path needs

            _numba = numba
        except Exception:  # pragma: no cover - depends on the environment
            _numba = False
    return _numba


def numba_available() -> bool:
    """True if numba can be imported (whatever ``PFC_NO_NUMBA`` says)."""
    return bool(_import_numba())


def enabled() -> bool:
    """True if new fast-loop objects should use the compiled kernels.

    False when ``PFC_NO_NUMBA`` is "1"/"true"/"yes"/"on" or numba is not importable.
    """
    if os.environ.get("PFC_NO_NUMBA", "").strip().lower() in _TRUE:
        return False
    return numba_available()


# --------------------------------------------------------------------------- kernels
# Plain Python functions; `get` compiles them. Shapes: half plane (N, H) with
# H = N//2 + 1, layers (L, N, H), flat maps (N*N,).


def _ftr_load(sx, sy, s):
    """Copy the two slope maps into the FTR's (2, N, N) working buffer."""
    n0, n1 = sx.shape
    for i in range(n0):
        for j in range(n1):
            s[0, i, j] = sx[i, j]
            s[1, i, j] = sy[i, j]


def _ftr_load_z(sx, sy, z):
    """``z = sx + i sy`` (N, N): both slope maps in one complex buffer for one complex FFT."""
    n0, n1 = sx.shape
    for i in range(n0):
        for j in range(n1):
            z[i, j] = complex(sx[i, j], sy[i, j])


def _ftr_combine(x, h, out, sums, count):
    """``out = h[0] x[0] + h[1] x[1]`` after the forward FFT ``x`` (2, N, H) of the slopes.

    The (0, 0) bins are the sums of the two slope maps: they go to
    ``sums / count`` (2,) (the mean slopes; a reduction would be a sequential
    dependency chain here). Returns False, leaving ``out`` untouched, if
    either sum is not finite (a NaN/inf in the slopes, or overflow).
    """
    s0 = x[0, 0, 0].real
    s1 = x[1, 0, 0].real
    if not (np.isfinite(s0) and np.isfinite(s1)):
        return False
    sums[0] = s0 / count
    sums[1] = s1 / count
    n0, n1 = out.shape
    for i in range(n0):
        for j in range(n1):
            out[i, j] = x[0, i, j] * h[0, i, j] + x[1, i, j] * h[1, i, j]
    return True


def _pfc_step(r, c, hist, head, alphas, b, t, d):
    """One step of the telescoped PFC recursion (see PredictiveController), in place.

    ``c`` (m, N, H): innovation coefficients; ``hist`` (max(m, 1), N, H): ring
    of past innovations, ``hist[(head + i) % m]`` = e[t-1-i]; the slot of
    e[t-m] receives e[t] (the caller moves ``head``). ``t`` (L, N, H) layer
    predictions, ``d`` (N, H) output.
    """
    m = c.shape[0]
    nl = t.shape[0]
    n0, n1 = r.shape
    slot = (head + m - 1) % m if m > 0 else 0
    for i in range(n0):
        for j in range(n1):
            if m > 0:
                acc = c[0, i, j] * hist[head, i, j]
                for k in range(1, m):
                    acc = acc + c[k, i, j] * hist[(head + k) % m, i, j]
                e = r[i, j] - acc
                hist[slot, i, j] = e
            else:
                e = r[i, j]
            tj = t[0, i, j] * alphas[0, i, j] + b[0, i, j] * e
            t[0, i, j] = tj
            acc_d = tj
            for layer in range(1, nl):
                tj = t[layer, i, j] * alphas[layer, i, j] + b[layer, i, j] * e
                t[layer, i, j] = tj
                acc_d = acc_d + tj
            d[i, j] = acc_d


def _integrator_step(r, gains, c, leak):
    """``c = leak c + gains r`` per mode (the leaky-integrator controller)."""
    n0, n1 = r.shape
    for i in range(n0):
        for j in range(n1):
            c[i, j] = c[i, j] * leak + gains[i, j] * r[i, j]


def _loop_pol(r, oldest, gain, use_gain, pol, index, matrix, act):
    """POL: ``pol = r + g d[n-D]``, plus ``matrix @ act`` at the flat ``index`` (woofer terms)."""
    n0, n1 = r.shape
    if use_gain:
        for i in range(n0):
            for j in range(n1):
                pol[i, j] = r[i, j] + oldest[i, j] * gain[i, j]
    else:
        for i in range(n0):
            for j in range(n1):
                pol[i, j] = r[i, j] + oldest[i, j]
    _pol_woofer_terms(pol, index, matrix, act)


def _pol_woofer_terms(pol, index, matrix, act):
    """``pol.flat[index] += matrix @ act``: what the FTR sees of the woofer beyond ``g d``."""
    n1 = pol.shape[1]
    na = act.shape[0]
    for k in range(index.shape[0]):
        acc = 0j
        for a in range(na):
            acc += matrix[k, a] * act[a]
        p = index[k]
        i = p // n1
        pol[i, p - i * n1] += acc


def _chain_split(d, surface, w_share, tilt_t, tt, use_tt, t_share):
    """Tweeter share ``t_share = d - surface`` (flat N*N) and the woofer's tilt, in place.

    ``surface = [w_d, tt] @ tw`` comes from BLAS (as ``w_d = R d``): a mat-vec
    is a reduction, which compiled code without reassociation runs as one
    serial chain, slower than BLAS. The tilt goes to the woofer only:
    ``w_share = w_d + tilt_t @ tt``.
    """
    npx = d.shape[0]
    for p in range(npx):
        t_share[p] = d[p] - surface[p]
    if use_tt:
        for a in range(w_share.shape[0]):
            w_share[a] += tilt_t[a, 0] * tt[0] + tilt_t[a, 1] * tt[1]


def _integrate(c, share, prev, leak, stroke, mode, clip_total):
    """One DM's differentiator + leaky integrator with clipping (see dm_chain._Integrator).

    ``mode`` 0: exact (no clip since reset, ``c = share``); 1: plain
    differencing; 2: leak-matched. Returns the number of actuators clipped;
    on a first clip in mode 0 the differentiator memory takes the share.
    """
    npx = c.shape[0]
    if mode == 0:
        for p in range(npx):
            c[p] = share[p]
    elif mode == 1:
        for p in range(npx):
            c[p] = c[p] * leak + share[p] - prev[p]
            prev[p] = share[p]
    else:
        for p in range(npx):
            c[p] = (c[p] - prev[p]) * leak + share[p]
            prev[p] = share[p]
    over = False
    for p in range(npx):
        if c[p] > stroke or c[p] < -stroke:
            over = True
            break
    if not over:
        return 0
    return _clip_tail(c, share, prev, stroke, mode, clip_total)


def _clip_tail(c, share, prev, stroke, mode, clip_total):
    """The clipping part of :func:`_integrate`, once some ``|c| > stroke``: returns the number clipped."""
    npx = c.shape[0]
    if mode == 0:
        for p in range(npx):
            prev[p] = share[p]
    k = 0
    for p in range(npx):
        v = c[p]
        if abs(v) > stroke:
            k += 1
            clip_total[p] += 1
        if v > stroke:
            c[p] = stroke
        elif v < -stroke:
            c[p] = -stroke
    return k


def _tilt_loop(z, want_sums, count, sums, tt, tt_mode, tt_gain, tt_leak, tt_out):
    """The mean slopes from the (0, 0) bin (with ``want_sums``) and the tip/tilt integrator of ``tt_mode``.

    False, with nothing written, if the mean slopes are not finite. ``tt`` holds
    ``(tx, ty, cx, cy, mirror cx, mirror cy)``; the command goes to ``tt_out``
    (:data:`TT_WOOFER`) or to ``tt[4:6]`` (:data:`TT_MIRROR`).
    """
    if want_sums:
        s0 = z[0, 0].real
        s1 = z[0, 0].imag
        if not (np.isfinite(s0) and np.isfinite(s1)):
            return False
        sums[0] = s0 / count
        sums[1] = s1 / count
    if tt_mode != TT_NONE:
        tx = sums[0]
        ty = sums[1]
        cx = tt_leak * tt[2] + tt_gain * tx
        cy = tt_leak * tt[3] + tt_gain * ty
        tt[0] = tx
        tt[1] = ty
        tt[2] = cx
        tt[3] = cy
        if tt_mode == TT_WOOFER:
            tt_out[0] = cx
            tt_out[1] = cy
        else:
            tt[4] = cx
            tt[5] = cy
    return True


def _loop_front(z, want_sums, oldest, act, head, tt_gain, tt_leak,
                ab, count, sums, r, gain, use_gain, pol, index, matrix,
                c, hist, alphas, a0r, a0_real, b, t, tt, tt_mode, tt_out, layers):
    """Everything of a closed-loop PFC frame between the forward and the inverse FFT, one pass per mode.

    The arguments that change from frame to frame come first, so that the
    caller passes the others as one prepared tuple. ``z`` (N, N) is the complex FFT of ``sx + i sy`` (both slope maps in one
    transform, cheaper than two real ones); the FTR's filters come as
    ``ab = [(h_x - i h_y) / 2, (h_x + i h_y) / 2]``, so that
    ``h_x X + h_y Y = ab[0] z[k] + ab[1] conj(z[-k])`` with ``X``, ``Y`` the
    real FFTs of the maps (the same filter combination as
    :func:`_ftr_combine`, to rounding). Per mode then: ``pol = r + g d[n-D]``
    (``g`` real) with ``d[n-D]`` read from ``oldest`` (see :func:`_loop_pol`),
    then the PFC recursion (see :func:`_pfc_step`) whose output ``d[n]``
    overwrites ``oldest`` (the loop's ring slot); then the woofer POL terms.
    A real factor times a complex number is written as two real products
    (``g``; the static layer's ``alpha`` as ``a0r`` when ``a0_real``): the
    complex product with a zero imaginary part gives the same values (up to
    the sign of zeros) with twice the work. With ``want_sums`` the (0, 0) bin
    gives the mean slopes ``sums`` and the finiteness check: returns False,
    with nothing written, if either is not finite.

    Tip/tilt (``tt_mode`` :data:`TT_WOOFER`: to the woofer, :data:`TT_MIRROR`: to a tip/tilt
    mirror; :data:`TT_NONE`: not managed): one step of the loop's leaky integrator on the mean slopes
    ``sums``, as ``FastLoop._update_tip_tilt``. ``tt`` (6,) is the loop's
    buffer ``[residual x, y, integrator x, y, mirror command x, y]``; the
    command also goes to ``tt_out`` (2,) (the chain's tilt input) with
    :data:`TT_WOOFER`, to the mirror entries with :data:`TT_MIRROR`.

    ``layers`` is a tuple of ``L`` (the number of PFC layers) zeros: its
    length is a compile-time constant, so each ``L`` gets its own machine
    code with the per-layer loop unrolled, which removes the loop's per-mode
    overhead (docs/BENCHMARKS.md); :func:`get` ``(..., layers=L)``.
    """
    if not _tilt_loop(z, want_sums, count, sums, tt, tt_mode, tt_gain, tt_leak, tt_out):
        return False
    m = c.shape[0]
    nl = len(layers)  # == t.shape[0]; a constant of this specialisation
    slot = (head + m - 1) % m if m > 0 else 0
    n0, n1 = r.shape
    for i in range(n0):
        ic = n0 - i if i > 0 else 0  # row of -k
        for j in range(n1):
            jc = n0 - j if j > 0 else 0  # column of -k (the grid is square)
            rij = ab[0, i, j] * z[i, j] + ab[1, i, j] * z[ic, jc].conjugate()
            r[i, j] = rij
            o = oldest[i, j]
            if use_gain:
                g = gain[i, j]
                pol[i, j] = rij + complex(o.real * g, o.imag * g)
            else:
                pol[i, j] = rij + o
            # the PFC recursion, exactly as in _pfc_step (inline: a helper call per mode costs reference counting)
            if m > 0:
                acc = c[0, i, j] * hist[head, i, j]
                for k in range(1, m):
                    acc = acc + c[k, i, j] * hist[(head + k) % m, i, j]
                e = rij - acc
                hist[slot, i, j] = e
            else:
                e = rij
            t0 = t[0, i, j]
            if a0_real:
                a = a0r[i, j]
                tj = complex(t0.real * a, t0.imag * a) + b[0, i, j] * e
            else:
                tj = t0 * alphas[0, i, j] + b[0, i, j] * e
            t[0, i, j] = tj
            acc_d = tj
            for layer in range(1, nl):
                tj = t[layer, i, j] * alphas[layer, i, j] + b[layer, i, j] * e
                t[layer, i, j] = tj
                acc_d = acc_d + tj
            oldest[i, j] = acc_d
    _pol_woofer_terms(pol, index, matrix, act)
    return True


def _loop_front_modes(z, want_sums, oldest, act, tt_gain, tt_leak, ab, count, sums, r, gain, use_gain, pol, index,
                      matrix, tt, tt_mode, tt_out):
    """:func:`_loop_front` without the PFC recursion: residual modes ``r``, POL and tip/tilt of a closed frame.

    For a controller that is stepped on its own between this kernel and the DM chain (no fused
    recursion): the FTR's combination of the ``sx + i sy`` spectrum ``z`` into ``r``, the mean
    slopes from the (0, 0) bin with ``want_sums`` (False, nothing written, if not finite), the
    tip/tilt integrator for ``tt_mode`` :data:`TT_WOOFER` / :data:`TT_MIRROR` (:data:`TT_NONE`:
    none, or the controller's own tilt loop, which the caller runs), ``pol = r + g d[n-D]``
    with ``d[n-D]`` read from ``oldest`` (``g`` real), then the woofer POL terms. Same arithmetic
    per mode as :func:`_loop_front`.
    """
    if not _tilt_loop(z, want_sums, count, sums, tt, tt_mode, tt_gain, tt_leak, tt_out):
        return False
    n0, n1 = r.shape
    for i in range(n0):
        ic = n0 - i if i > 0 else 0  # row of -k
        for j in range(n1):
            jc = n0 - j if j > 0 else 0  # column of -k (the grid is square)
            rij = ab[0, i, j] * z[i, j] + ab[1, i, j] * z[ic, jc].conjugate()
            r[i, j] = rij
            o = oldest[i, j]
            if use_gain:
                g = gain[i, j]
                pol[i, j] = rij + complex(o.real * g, o.imag * g)
            else:
                pol[i, j] = rij + o
    _pol_woofer_terms(pol, index, matrix, act)
    return True


def _chain_back(d, act_out, use_tt, wmode, tmode, surface, w_share, tilt_t, tt, t_share,
                wc, wprev, wleak, wstroke, wclips, tc, tprev, tleak, tstroke, tclips, clipped):
    """The DM chain after the BLAS products: split (:func:`_chain_split`), both integrators
    (:func:`_integrate`, woofer then tweeter), the woofer command (and, with ``use_tt``, the tilt
    command) copied into ``act_out`` (the loop's actuator ring slot); clip counts into ``clipped`` (2,).
    Returns the total clipped (0 in a normal frame: the caller books the counts only when not).
    The per-frame arguments come first (the rest is one prepared tuple at the call site).
    """
    if tmode == 0:
        # exact tweeter (nothing clipped since reset, the usual case): split, copy and stroke check
        # in one pass instead of three (same values as _chain_split + _integrate)
        over = False
        for p in range(d.shape[0]):
            v = d[p] - surface[p]
            t_share[p] = v
            tc[p] = v
            over = over | (v > tstroke) | (v < -tstroke)
        if use_tt:
            for a in range(w_share.shape[0]):
                w_share[a] += tilt_t[a, 0] * tt[0] + tilt_t[a, 1] * tt[1]
        kw = _integrate(wc, w_share, wprev, wleak, wstroke, wmode, wclips)
        kt = _clip_tail(tc, t_share, tprev, tstroke, 0, tclips) if over else 0
    else:
        _chain_split(d, surface, w_share, tilt_t, tt, use_tt, t_share)
        kw = _integrate(wc, w_share, wprev, wleak, wstroke, wmode, wclips)
        kt = _integrate(tc, t_share, tprev, tleak, tstroke, tmode, tclips)
    clipped[0] = kw
    clipped[1] = kt
    na = wc.shape[0]
    for a in range(na):
        act_out[a] = wc[a]
    if use_tt:
        act_out[na] = tt[0]
        act_out[na + 1] = tt[1]
    return kw + kt


def _mirror_slopes(t, woofer_slopes, tt, use_tt, ap, use_ap, out):
    """The interaction model's slopes (see pfc_core.lmmse.MirrorSlopeModel) of the tweeter command ``t``.

    Fried slopes of ``t`` (N, N) on the subaperture corners, periodic (pixel ``(y, x)`` on
    corner ``(y, x)``), plus ``woofer_slopes`` (2, N, N) (the woofer's, from BLAS), plus the
    plane ``tt`` with ``use_tt``, times the aperture ``ap`` with ``use_ap``; into ``out``
    (2, N, N). The numpy model's arithmetic, element by element, in its order.
    """
    n = t.shape[0]
    for y in range(n):
        y1 = y + 1 if y + 1 < n else 0
        for x in range(n):
            x1 = x + 1 if x + 1 < n else 0
            c00 = t[y, x]
            c01 = t[y, x1]
            c10 = t[y1, x]
            c11 = t[y1, x1]
            sx = 0.5 * ((c01 - c00) + (c11 - c10)) + woofer_slopes[0, y, x]
            sy = 0.5 * ((c10 - c00) + (c11 - c01)) + woofer_slopes[1, y, x]
            if use_tt:
                sx = sx + tt[0]
                sy = sy + tt[1]
            if use_ap:
                sx = sx * ap[y, x]
                sy = sy * ap[y, x]
            out[0, y, x] = sx
            out[1, y, x] = sy


def _lmmse_front(r, oldest, gain, g_fwd, spec):
    """POL modes ``r + g d[n-D]`` (``g`` real) through the forward model: ``spec[c] = g_fwd[c] pol`` (complex64).

    The two spectra go to a single-precision inverse FFT: the history they feed is float32.
    """
    n0, n1 = r.shape
    for i in range(n0):
        for j in range(n1):
            o = oldest[i, j]
            g = gain[i, j]
            pol = r[i, j] + complex(o.real * g, o.imag * g)
            spec[0, i, j] = g_fwd[0, i, j] * pol
            spec[1, i, j] = g_fwd[1, i, j] * pol


def _lmmse_push(s, tilt, hist, hist_t, t_cols, head, top, left, pred):
    """Newest POL slopes ``s + tilt`` into slot ``head`` of the padded history; returns the innovation's sum of squares.

    ``s`` (2, N, N) float32, ``tilt`` (2,); ``hist`` (p, 2, rows, size) with the grid at row
    ``top``, column ``left`` and the edges replicated into the margins (so the prediction reads
    windows without clamping). ``hist_t`` (p, 2, size, rows) is the same history transposed,
    kept only in the columns ``t_cols`` (padded coordinates) that the prediction's column runs
    read (``hist_t`` may be empty). The innovation is ``s + tilt - pred`` with ``pred``
    (2, N, N) the prediction made ``D`` frames ago.
    """
    n = s.shape[1]
    rows = hist.shape[2]
    size = hist.shape[3]
    e = 0.0
    for c in range(2):
        t = tilt[c]
        for y in range(rows):
            src = s[c, min(max(y - top, 0), n - 1)]
            dst = hist[head, c, y]
            v = np.float32(src[0] + t)
            for x in range(left):
                dst[x] = v
            for x in range(n):
                dst[left + x] = np.float32(src[x] + t)
            v = np.float32(src[n - 1] + t)
            for x in range(left + n, size):
                dst[x] = v
        for k in range(t_cols.shape[0]):
            xp = t_cols[k]
            dst = hist_t[head, c, xp]
            xx = min(max(xp - left, 0), n - 1)
            v = np.float32(s[c, 0, xx] + t)
            for y in range(top):
                dst[y] = v
            for y in range(n):
                dst[top + y] = np.float32(s[c, y, xx] + t)
            v = np.float32(s[c, n - 1, xx] + t)
            for y in range(top + n, rows):
                dst[y] = v
        for y in range(n):
            src = s[c, y]
            old = pred[c, y]
            for x in range(n):
                d = np.float32(src[x] + t) - old[x]
                e += d * d
    return e


def _lmmse_taps(h, base, step, count, w0, w1, k, transposed, o0, o1, first):
    """One lag and slope axis of the prediction over ``count`` consecutive outputs (3 x 3 taps, two outputs).

    ``o_c[i] (+)= sum_ab w_c[k + 3a + b] h[base + i + a * step + b]`` (``first``: ``=``); in a
    transposed history the roles of ``a`` and ``b`` swap (``h[base + i + b * step + a]``). Three
    row slices and nine scalar weights: a loop LLVM vectorises.
    """
    if transposed:
        a0, a1, a2, a3, a4, a5, a6, a7, a8 = (w0[k], w0[k + 3], w0[k + 6], w0[k + 1], w0[k + 4], w0[k + 7],
                                              w0[k + 2], w0[k + 5], w0[k + 8])
        b0, b1, b2, b3, b4, b5, b6, b7, b8 = (w1[k], w1[k + 3], w1[k + 6], w1[k + 1], w1[k + 4], w1[k + 7],
                                              w1[k + 2], w1[k + 5], w1[k + 8])
    else:
        a0, a1, a2, a3, a4, a5, a6, a7, a8 = (w0[k], w0[k + 1], w0[k + 2], w0[k + 3], w0[k + 4], w0[k + 5],
                                              w0[k + 6], w0[k + 7], w0[k + 8])
        b0, b1, b2, b3, b4, b5, b6, b7, b8 = (w1[k], w1[k + 1], w1[k + 2], w1[k + 3], w1[k + 4], w1[k + 5],
                                              w1[k + 6], w1[k + 7], w1[k + 8])
    r0 = h[base : base + count + 2]
    r1 = h[base + step : base + step + count + 2]
    r2 = h[base + 2 * step : base + 2 * step + count + 2]
    if first:
        for i in range(count):
            h0, h1, h2 = r0[i], r0[i + 1], r0[i + 2]
            h3, h4, h5 = r1[i], r1[i + 1], r1[i + 2]
            h6, h7, h8 = r2[i], r2[i + 1], r2[i + 2]
            o0[i] = a0 * h0 + a1 * h1 + a2 * h2 + a3 * h3 + a4 * h4 + a5 * h5 + a6 * h6 + a7 * h7 + a8 * h8
            o1[i] = b0 * h0 + b1 * h1 + b2 * h2 + b3 * h3 + b4 * h4 + b5 * h5 + b6 * h6 + b7 * h7 + b8 * h8
    else:
        for i in range(count):
            h0, h1, h2 = r0[i], r0[i + 1], r0[i + 2]
            h3, h4, h5 = r1[i], r1[i + 1], r1[i + 2]
            h6, h7, h8 = r2[i], r2[i + 1], r2[i + 2]
            o0[i] += a0 * h0 + a1 * h1 + a2 * h2 + a3 * h3 + a4 * h4 + a5 * h5 + a6 * h6 + a7 * h7 + a8 * h8
            o1[i] += b0 * h0 + b1 * h1 + b2 * h2 + b3 * h3 + b4 * h4 + b5 * h5 + b6 * h6 + b7 * h7 + b8 * h8


def _lmmse_predict(hist, hist_t, rows, size, p, head, n_lags, shifts, top, left, w_int, w_all, segments, singles,
                   scratch, ap_weight, out, tilt):
    """The flow-following prediction ``out`` (2, N, N) and its tilt from the padded history (pfc_core.lmmse).

    ``hist`` / ``hist_t``: the flat histories of :func:`_lmmse_push` (``rows`` x ``size`` per
    plane; ``hist_t`` may be empty when no segment is a column). Lag ``j`` is slot
    ``(head + j) % p``, its window centred ``shifts[j]`` (dy, dx) upwind; weights in
    ``(lag, axis, a, b)`` order, ``w_int`` (2, R) the interior class's, ``w_all`` (C, 2, R) all.

    1. Every subaperture gets the interior class's weights: per lag and axis one pass of nine
       taps over the whole plane in the padded row stride (the columns past N are computed and
       dropped), into ``scratch`` (2, N * size + tail).
    2. The other classes' subapertures are recomputed: ``segments`` (S, 5) rows
       ``(transposed, y0, x0, length, class)`` are runs of one class along a row (``transposed``
       0, in ``hist``) or a column (1, in ``hist_t``, where a column is contiguous), computed
       the same way into the scratch's tail and scattered; ``singles`` (E, 2) rows
       ``(flat position in the padded stride, class)`` are lone subapertures, whose windows are
       gathered into the tail and dotted with their weights.
    3. The result is copied out, and ``tilt`` (2,) = ``sum(out * ap_weight)`` (the mean over the
       aperture).
    """
    n = out.shape[1]
    plane = rows * size
    count = (n - 1) * size + n  # last output + 1, in the padded stride
    s0 = scratch[0]
    s1 = scratch[1]
    for j in range(n_lags):
        slot = (head + j) % p
        dy = shifts[j, 0]
        dx = shifts[j, 1]
        for c in range(2):
            base = (slot * 2 + c) * plane + (top - dy - 1) * size + (left - dx - 1)
            _lmmse_taps(hist, base, size, count, w_int[0], w_int[1], (j * 2 + c) * 9, False, s0, s1,
                        j == 0 and c == 0)
    t0 = scratch[0, n * size :]
    t1 = scratch[1, n * size :]
    for g in range(segments.shape[0]):
        transposed = segments[g, 0] != 0
        y0 = segments[g, 1]
        x0 = segments[g, 2]
        length = segments[g, 3]
        w = w_all[segments[g, 4]]
        for j in range(n_lags):
            slot = (head + j) % p
            dy = shifts[j, 0]
            dx = shifts[j, 1]
            for c in range(2):
                if transposed:
                    base = (slot * 2 + c) * plane + (left - dx - 1 + x0) * rows + (top - dy - 1 + y0)
                    _lmmse_taps(hist_t, base, rows, length, w[0], w[1], (j * 2 + c) * 9, True, t0, t1,
                                j == 0 and c == 0)
                else:
                    base = (slot * 2 + c) * plane + (top - dy - 1 + y0) * size + (left - dx - 1 + x0)
                    _lmmse_taps(hist, base, size, length, w[0], w[1], (j * 2 + c) * 9, False, t0, t1,
                                j == 0 and c == 0)
        if transposed:
            for e in range(length):
                q = (y0 + e) * size + x0
                s0[q] = t0[e]
                s1[q] = t1[e]
        else:
            q = y0 * size + x0
            for e in range(length):
                s0[q + e] = t0[e]
                s1[q + e] = t1[e]
    for g in range(singles.shape[0]):
        q = singles[g, 0]
        w = w_all[singles[g, 1]]
        w0 = w[0]
        w1 = w[1]
        r = 0
        for j in range(n_lags):
            slot = (head + j) % p
            corner = slot * 2 * plane + (top - shifts[j, 0] - 1) * size + (left - shifts[j, 1] - 1) + q
            for c in range(2):
                for a in range(3):
                    row = corner + c * plane + a * size
                    t0[r] = hist[row]
                    t0[r + 1] = hist[row + 1]
                    t0[r + 2] = hist[row + 2]
                    r += 3
        acc0 = np.float32(0.0)
        acc1 = np.float32(0.0)
        for i in range(r):
            acc0 += w0[i] * t0[i]
            acc1 += w1[i] * t0[i]
        s0[q] = acc0
        s1[q] = acc1
    m0 = 0.0
    m1 = 0.0
    for y in range(n):
        for x in range(n):
            v0 = s0[y * size + x]
            v1 = s1[y * size + x]
            out[0, y, x] = v0
            out[1, y, x] = v1
            a = ap_weight[y * n + x]
            m0 += a * v0
            m1 += a * v1
    tilt[0] = m0
    tilt[1] = m1


def _lmmse_command(spec, h_cmd, d, ring_slot):
    """The command ``d = h_cmd[0] spec[0] + h_cmd[1] spec[1]`` (the FTR of the predicted slopes over ``g``).

    Written to ``d`` and to ``ring_slot``.
    """
    n0, n1 = d.shape
    for i in range(n0):
        for j in range(n1):
            v = spec[0, i, j] * h_cmd[0, i, j] + spec[1, i, j] * h_cmd[1, i, j]
            d[i, j] = v
            ring_slot[i, j] = v


_PY = {
    "ftr_load": _ftr_load,
    "ftr_load_z": _ftr_load_z,
    "ftr_combine": _ftr_combine,
    "pfc_step": _pfc_step,
    "integrator_step": _integrator_step,
    "loop_pol": _loop_pol,
    "chain_split": _chain_split,
    "integrate": _integrate,
    "loop_front": _loop_front,
    "loop_front_modes": _loop_front_modes,
    "chain_back": _chain_back,
    "mirror_slopes": _mirror_slopes,
    "lmmse_front": _lmmse_front,
    "lmmse_push": _lmmse_push,
    "lmmse_predict": _lmmse_predict,
    "lmmse_command": _lmmse_command,
}

# Helpers the kernels call: compiled first and bound to these module names (see `get`).
_HELPERS = {"_pol_woofer_terms": _pol_woofer_terms, "_tilt_loop": _tilt_loop,
            "_chain_split": _chain_split, "_integrate": _integrate, "_clip_tail": _clip_tail,
            "_lmmse_taps": _lmmse_taps}

#: Kernels allowed to reassociate sums (``fastmath``): those whose numpy path sums in another order
#: anyway, so nothing is to be reproduced bit for bit (the lmmse prediction's dot products).
_REASSOCIATED = frozenset({"lmmse_predict", "lmmse_push"})
#: The reassociating kernels' LLVM flags: contraction and reassociation, but no assumption that
#: values are finite (a NaN must come out as a NaN, not as whatever the optimiser assumed).
_FASTMATH = frozenset({"contract", "reassoc", "nsz", "arcp"})

#: Names accepted by :func:`get`.
KERNEL_NAMES = tuple(_PY)


def _signatures(nb):
    t = nb.types
    f1, f3 = t.float64[::1], t.float64[:, :, ::1]
    c2, c3 = t.complex128[:, ::1], t.complex128[:, :, ::1]
    i1 = t.int64[::1]
    f32_4 = t.float32[:, :, :, ::1]

    def ro(dtype, ndim):  # read-only inputs: writable arrays convert to these too
        return t.Array(dtype, ndim, "C", readonly=True)

    rf1, rf2 = ro(t.float64, 1), ro(t.float64, 2)
    rc2, rc3 = ro(t.complex128, 2), ro(t.complex128, 3)
    ri1 = ro(t.int64, 1)
    return {
        "ftr_load": t.void(rf2, rf2, f3),
        "ftr_combine": t.boolean(rc3, rc3, c2, f1, t.float64),
        "pfc_step": t.void(rc2, rc3, c3, t.int64, rc3, rc3, c3, c2),
        "integrator_step": t.void(rc2, rc2, c2, t.float64),
        "loop_pol": t.void(rc2, rc2, rc2, t.boolean, c2, ri1, rc2, rf1),
        "chain_split": t.void(rf1, rf1, f1, rf2, rf1, t.boolean, f1),
        "integrate": t.int64(f1, rf1, f1, t.float64, t.float64, t.int64, i1),
        "ftr_load_z": t.void(rf2, rf2, c2),
        # a function of the number of layers (see _loop_front)
        "loop_front": lambda n_layers: t.boolean(rc2, t.boolean, c2, rf1, t.int64, t.float64, t.float64,
                                                 rc3, t.float64, f1, c2, rf2, t.boolean, c2, ri1, rc2,
                                                 rc3, c3, rc3, rf2, t.boolean, rc3, c3, f1, t.int64, f1,
                                                 t.UniTuple(t.int64, n_layers)),
        "loop_front_modes": t.boolean(rc2, t.boolean, c2, rf1, t.float64, t.float64, rc3, t.float64, f1, c2, rf2,
                                      t.boolean, c2, ri1, rc2, f1, t.int64, f1),
        "mirror_slopes": t.void(rf2, ro(t.float64, 3), rf1, t.boolean, rf2, t.boolean, f3),
        "lmmse_front": t.void(rc2, rc2, rf2, rc3, t.complex64[:, :, ::1]),
        "lmmse_push": t.float64(ro(t.float32, 3), rf1, f32_4, f32_4, ri1, t.int64, t.int64, t.int64,
                                ro(t.float32, 3)),
        "lmmse_predict": t.void(ro(t.float32, 1), ro(t.float32, 1), t.int64, t.int64, t.int64, t.int64, t.int64,
                                ro(t.int64, 2), t.int64, t.int64, ro(t.float32, 2), ro(t.float32, 3),
                                ro(t.int64, 2), ro(t.int64, 2), t.float32[:, ::1], rf1, t.float32[:, :, ::1], f1),
        "lmmse_command": t.void(ro(t.complex64, 3), rc3, c2, c2),
        "chain_back": t.int64(rf1, f1, t.boolean, t.int64, t.int64, rf1, f1, rf2, rf1, f1,
                              f1, f1, t.float64, t.float64, i1, f1, f1, t.float64, t.float64, i1, i1),
    }


def cache_dirs(py_file: str = __file__) -> list[str]:
    """Where numba's cache locators look for the cache of functions defined in ``py_file``, in order.

    ``NUMBA_CACHE_DIR`` (a subdirectory named after the source directory), else
    ``__pycache__`` next to the file (when writable), else the per-user cache
    directory (same subdirectory name); no import of numba.
    """
    src = os.path.dirname(os.path.abspath(py_file))
    sub = f"{os.path.basename(src)}_{hashlib.sha1(src.encode()).hexdigest()}"
    if os.environ.get("NUMBA_CACHE_DIR"):
        return [os.path.join(os.environ["NUMBA_CACHE_DIR"], sub)]
    home = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return [os.path.join(src, "__pycache__"), os.path.join(home, "numba", sub)]


_source_digest: bytes | None = None


def _cache_serves(py, layers: int | None) -> bool:
    """True if numba's cache has a fresh entry for ``py`` (and, for a layered kernel, its ``layers``).

    Read as bytes, without unpickling (see :mod:`services.kernel_cache`): the index must hold
    the SHA-256 of this file's content (numba's stamp) and, for a layered kernel, the
    ``UniTuple(int64 x L)`` of its signature. Then the load needs no lock: a loaded machine must
    not make a process wait for another one's (possibly starved) cache load.
    """
    global _source_digest
    try:
        if _source_digest is None:
            with open(__file__, "rb") as f:
                _source_digest = hashlib.sha256(f.read()).digest()
        prefix = f"{os.path.splitext(os.path.basename(__file__))[0]}.{py.__name__}-"
        for d in cache_dirs():
            try:
                names = [n for n in os.listdir(d) if n.startswith(prefix) and n.endswith(".nbi")]
            except OSError:
                continue
            for n in names:
                with open(os.path.join(d, n), "rb") as f:
                    data = f.read()
                if _source_digest in data and (layers is None or f"UniTuple(int64 x {layers})".encode() in data):
                    return True
    except OSError:
        return False
    return False


@contextmanager
def _compile_lock(name: str, skip: bool = False):
    """Hold an exclusive lock (``flock``) on ``<cache dir>/<name>.compile.lock`` while numba
    compiles ``name``; no lock with ``skip`` (the cache serves it), without a writable cache
    directory or without ``fcntl``."""
    fd = None
    if skip:
        yield
        return
    try:
        import fcntl

        for d in cache_dirs():
            try:
                os.makedirs(d, exist_ok=True)
                fd = os.open(os.path.join(d, f"{name}.compile.lock"), os.O_RDWR | os.O_CREAT, 0o666)
                break
            except OSError:
                continue
        if fd is not None:
            fcntl.flock(fd, fcntl.LOCK_EX)
    except (ImportError, OSError):
        pass
    try:
        yield
    finally:
        if fd is not None:
            os.close(fd)  # releases the lock


_helpers_bound = False


def _bind_helpers(nb) -> None:
    """Replace the helpers' module names by compiled versions, so kernels can call them (lock held)."""
    global _helpers_bound
    if _helpers_bound:
        return
    g = globals()
    for hname, py in _HELPERS.items():
        # inlined at the numba IR level: a call per mode with array arguments costs reference counting
        g[hname] = nb.njit(inline="always", cache=True, fastmath=False, nogil=True)(py)
    _helpers_bound = True


#: Kernels specialised per number of PFC layers (``layers=`` of :func:`get`), and the default.
LAYERED = ("loop_front",)
_DEFAULT_LAYERS = 4
#: Layer counts :func:`get` accepts for the layered kernels (one compilation each, cached).
MAX_LAYERS = 16


def get(name: str, layers: int | None = None):
    """The compiled kernel ``name`` (compiled, or loaded from the cache, on first request).

    ``layers``: for the kernels in :data:`LAYERED`, the number of PFC layers
    of the specialisation (default 4; 1 .. :data:`MAX_LAYERS`); ignored by the others.

    Raises
    ------
    KeyError
        Unknown kernel name.
    ValueError
        ``layers`` out of range.
    RuntimeError
        numba is not importable.
    """
    if name in LAYERED:
        layers = _DEFAULT_LAYERS if layers is None else int(layers)
        if not 1 <= layers <= MAX_LAYERS:
            raise ValueError(f"layers must be in 1..{MAX_LAYERS}, got {layers}")
        key = (name, layers)
    else:
        key = name
    fn = _compiled.get(key)
    if fn is not None:
        return fn
    py = _PY[name]
    nb = _import_numba()
    if not nb:
        raise RuntimeError("numba is not available; the numpy path must be used")
    with _lock:
        _bind_helpers(nb)
        fn = _compiled.get(key)
        if fn is None:
            sig = _signatures(nb)[name]
            if name in LAYERED:
                sig = sig(layers)
            # another process compiling it: wait, then load its result (no lock when it is cached)
            with _compile_lock(name, skip=_cache_serves(py, layers if name in LAYERED else None)):
                fn = nb.njit(sig, cache=True, fastmath=set(_FASTMATH) if name in _REASSOCIATED else False,
                               nogil=True)(py)
            _compiled[key] = fn
    return fn


def entry(name: str, layers: int | None = None):
    """The native entry point of kernel ``name``: the compiled code without numba's dispatch.

    numba's dispatcher resolves the type of every argument on every call, a
    cost per array argument that adds up over the fast loop's calls to a
    noticeable part of the frame (docs/BENCHMARKS.md); the entry point of the
    one explicit signature only unboxes them. It does **not**
    check types: callers pass only buffers they allocated with the kernel's
    dtypes and layouts, and inputs they have validated (dtype float64 /
    complex128, C-contiguous, expected shape). Use :func:`get` otherwise.

    Raises as :func:`get`.
    """
    fn = get(name, layers)
    return fn.overloads[fn.signatures[0]].entry_point


def warm_up(layers: Iterable[int] = ()) -> None:
    """Compile (or load from the cache) every kernel, the layered ones for the default 4 layers and
    for each count in ``layers`` (a controller requests its own count when it is built); no-op for
    what is done already or when numba is absent."""
    if numba_available():
        for name in KERNEL_NAMES:
            get(name)
        for name in LAYERED:
            for n_layers in layers:
                get(name, n_layers)
