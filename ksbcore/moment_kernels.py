"""Kernels of :func:`ksbcore.measure_moments`: stamps, separable weights,
batched sums and Newton centroid steps (no checks: arrays are valid and
consistent; :mod:`ksbcore.moments` validates them and builds the table).

How it is fast: every object's stamp is cut once (one strided gather per
stamp size) and kept while its centroid converges; all objects of a chunk
(up to ``chunk_pixels`` stamp pixels, whatever their stamp sizes) take their
Newton steps together, so the Python work per centroid pass is a few calls
per stamp size, not per object or per small chunk.  The weight is separable,
so the 25 sums of a stamp are two small matrix products (:func:`_sums`).

Bitwise the same whatever the BLAS thread count: a threaded BLAS splits a
large product (OpenBLAS: a stamp side above about 300 pixels, omega above
about 30 px) between its threads, which changes the order of the additions
and so the last bit of a sum; a dask worker runs BLAS on one thread, an
interactive process on as many as cores.  :func:`measure_all` therefore runs
the products on one BLAS thread (:func:`single_blas_thread`), whatever the
process's setting; products that small gain nothing from more threads.
"""

import contextlib
import functools
import threading

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from threadpoolctl import ThreadpoolController

from . import flags as F

#: The Newton Jacobian ``1 - C / omega^2`` is damped (a multiple of the unit
#: matrix added) so that its smallest eigenvalue is at least this, which bounds
#: how much noise in the weighted mean offset a step can amplify (x 50).
_NEWTON_MIN_EIGEN = 0.02
#: Order of the sums of the first centroid pass (3: second-order steps).
FIRST_ORDER = 3
#: A centroid that wanders further than this many omega from its input is
#: stopped (and flagged CENTROID_SHIFT and CENTROID_NOT_CONVERGED).
_RUNAWAY = 2.0
#: Above this omega (pixels) the pixel sums of w^2 d^p for a uniform variance
#: are taken as integrals (aliasing < 5e-10 relative).
_ALIAS_FREE_OMEGA = 1.5

PIXEL_FLAGS = F.EDGE | F.MASKED | F.NONFINITE
ORDER = 4  # moments up to 4th order: p, q = 0..4


# --------------------------------------------------------------------------
# One BLAS thread
# --------------------------------------------------------------------------

_blas_pins = threading.local()  # the calling thread's open blocks and its limiter


@functools.cache
def _blas_controller():
    """The loaded BLAS libraries (looked up once: a scan of the process's libraries)."""
    return ThreadpoolController()


@contextlib.contextmanager
def single_blas_thread():
    """BLAS on one thread inside the block (and the process's setting back after).

    The BLAS thread count is a process-wide setting, and only the main
    thread's setting takes effect here (OpenBLAS through threadpoolctl: a
    limit set from a ``threading.Thread`` changes no thread's bits, one set
    from the main thread changes every thread's; tests/test_exact_blas_threads.py).
    So each thread's outermost block sets and restores its own limit, and the
    main thread's is in force exactly while its block is open.  (A count shared
    between threads kept the main thread's limit on after its block had closed,
    for as long as another thread was inside one: the pixel PSF fit that
    followed on the main thread, whose last bits the thread count changes, then
    gave other bits, 2.7e-6 relative in the exact method's shear.)
    """
    depth = getattr(_blas_pins, "depth", 0)
    if depth == 0:
        _blas_pins.limiter = _blas_controller().limit(limits=1, user_api="blas")
    _blas_pins.depth = depth + 1
    try:
        yield
    finally:
        _blas_pins.depth -= 1
        if _blas_pins.depth == 0:
            _blas_pins.limiter.restore_original_limits()
            _blas_pins.limiter = None


# --------------------------------------------------------------------------
# Stamps
# --------------------------------------------------------------------------

class _Stamps:
    """Cuts ``(2h+1)^2`` stamps of one image (and its mask and variance map)
    about integer centres; the strided window views are built once per
    half-width."""

    def __init__(self, image, mask, variance, h):
        self.image, self.mask, self.h, self.m = image, mask, h, 2 * h + 1
        fits = image.shape[0] >= self.m and image.shape[1] >= self.m

        def window(arr):
            return sliding_window_view(arr, (self.m, self.m)) if fits and np.ndim(arr) == 2 else None

        self._win, self._mwin, self._vwin = window(image), window(mask), window(variance)

    def gather(self, arr, win, cx, cy, fill):
        """``arr[cy-h : cy+h+1, cx-h : cx+h+1]`` for every object,
        ``(n, m, m)``, ``fill`` off the array; and which stamps are inside."""
        m, h = self.m, self.h
        rows, cols = arr.shape
        x0, y0 = cx - h, cy - h
        inside = (x0 >= 0) & (y0 >= 0) & (x0 <= cols - m) & (y0 <= rows - m)
        if win is not None:
            # One strided gather for all (edge stamps clipped onto the image),
            # then the few edge stamps redone.
            out = win[np.minimum(np.maximum(y0, 0), rows - m), np.minimum(np.maximum(x0, 0), cols - m)]
            if inside.all():
                return out, inside
        else:
            out = np.empty((cx.size, m, m), dtype=arr.dtype)
        e = np.flatnonzero(~inside)
        out[e] = _edge_stamps(arr, x0[e], y0[e], m, fill)
        return out, inside

    def cut(self, cx, cy):
        """Float64 stamps with off-image and masked pixels set to zero, and
        their EDGE / MASKED flags.  Non-finite pixels are left in: they make
        the stamp's sums non-finite, and :meth:`repair` then deals with the
        few stamps that have them."""
        stamps, inside = self.gather(self.image, self._win, cx, cy, 0.0)
        stamps = stamps.astype(np.float64, copy=False)
        flags = np.where(inside, 0, F.EDGE)
        if self.mask is not None:
            bad, _ = self.gather(self.mask, self._mwin, cx, cy, False)
            k = np.flatnonzero(bad.any(axis=(1, 2)))
            if k.size:
                flags[k] |= F.MASKED
                stamps[k] = np.where(bad[k], 0.0, stamps[k])
        return stamps, flags

    @staticmethod
    def repair(stamps):
        """Zero the non-finite pixels of some stamps (flag NONFINITE)."""
        finite = np.isfinite(stamps)
        flags = np.where(finite.all(axis=(1, 2)), 0, F.NONFINITE)
        return np.where(finite, stamps, 0.0), flags

    def usable(self, cx, cy):
        """``(k, m, m)`` True where a stamp pixel is on the image, finite and
        not masked."""
        stamps, _ = self.gather(self.image, self._win, cx, cy, np.nan)
        good = np.isfinite(stamps)
        if self.mask is not None:
            good &= ~self.gather(self.mask, self._mwin, cx, cy, True)[0]
        return good


def _edge_stamps(arr, x0, y0, m, fill):
    """``(k, m, m)`` stamps with corner ``(x0, y0)`` that cross the edge of
    ``arr``, ``fill`` off it.

    One block copy per stamp: only stamps that cross the edge come here (a
    minority: for the large galaxies of an 800-px chip about one in six),
    and an element-wise gather of their pixels cost four times these copies."""
    rows, cols = arr.shape
    out = np.full((x0.size, m, m), fill, dtype=arr.dtype)
    r0, c0 = np.maximum(y0, 0), np.maximum(x0, 0)
    r1, c1 = np.minimum(y0 + m, rows), np.minimum(x0 + m, cols)
    for k in np.flatnonzero((r0 < r1) & (c0 < c1)).tolist():
        out[k, r0[k] - y0[k]:r1[k] - y0[k], c0[k] - x0[k]:c1[k] - x0[k]] = arr[r0[k]:r1[k], c0[k]:c1[k]]
    return out


# --------------------------------------------------------------------------
# Kernels (no checks: arrays are valid and consistent)
# --------------------------------------------------------------------------

def _profile(omega, h, square=False):
    """``(c, G)``: ``c = -1/(2 omega^2)`` (doubled for ``w^2``) and the
    object-independent factor ``G_j = exp(c j^2)``, ``j = -h..h``, of the
    weights, computed once per chunk."""
    c = (-1.0 if square else -0.5) / omega**2
    j = np.arange(-h, h + 1, dtype=np.float64)
    return c, np.exp(c[:, None] * (j * j))


def _weight_powers(o, c, G, h, order):
    """Weights times powers of the offset from the centroid, along x and y.

    ``o`` (2, n) is (stamp centre - centroid) in x and y per object,
    ``|o| <= STAMP_MARGIN + 1/2``, so the pixel at stamp index ``j`` sits at
    ``d = o + j`` (``j = -h..h``) from the centroid.  Returns ``wx, wy`` of shape ``(n, m, order+1)``, ``w(d)
    d^p``, with the unnormalised ``w(d) = exp(c d^2)`` and ``c, G`` from
    :func:`_profile` (``w^2`` when they were made with ``square=True``);
    eq:w_Gaussian's ``1 / (2 pi omega^2)`` is applied to the flux only (it
    cancels in J).

    ``np.exp`` costs ~10 ns a value on CPUs without AVX-512, so the weights
    use ``exp(c (o + j)^2) = exp(c o^2) E^j G_j`` with ``E = exp(2 c o)``: two
    exponentials per object and axis, the powers ``E^(j+h)`` by repeated
    doubling (relative error ~ log2(2h) ulp).
    """
    m = 2 * h + 1
    t = 2 * c * o
    d = o[:, :, None] + np.arange(-h, h + 1, dtype=np.float64)
    out = np.empty((order + 1,) + d.shape)
    if np.max(np.abs(t)) * m > 300:  # E^(2h) could overflow: direct
        np.exp(c[:, None] * (d * d), out=out[0])
    else:
        power = np.empty((m,) + o.shape)  # E^k, k = 0..2h, built in contiguous blocks
        power[0] = 1.0
        E = np.exp(t)
        k = 1
        while k < m:
            span = min(k, m - k)
            np.multiply(power[:span], E, out=power[k:k + span])
            E = E * E
            k += span
        # exp(c o^2) E^-h, in one exponential
        np.multiply(power.transpose(1, 2, 0), np.exp(c * o * (o - 2 * h))[..., None] * G, out=out[0])
    for p in range(1, order + 1):
        np.multiply(out[p - 1], d, out=out[p])
    out = out.transpose(1, 2, 3, 0)  # (2, n, m, P) view, m contiguous: BLAS takes it
    return out[0], out[1]


def _sums(stamps, wx, wy):
    """``M[n, q, p] = sum_xy dy^q dx^p w I`` (eq:iij_def, unnormalised weight)
    as two batched matrix products over the separable weight."""
    # (W_y^T S) W_x: ~15 % faster than W_y^T (S W_x) with OpenBLAS here.
    return np.matmul(np.matmul(np.swapaxes(wy, 1, 2), stamps), wx)


def _newton_step(M, omega):
    """Centroid update solving eq:centroid, to second order in the step.

    Moving the weight's centre by ``delta`` multiplies the weighted profile
    ``w I`` by ``exp(u . delta / omega^2)`` (``u`` the offset from the
    current centre), so its mean offset becomes, through the cumulants
    ``m, C, K`` (mean, covariance, third cumulant) of ``w I`` about the
    current centre, ``m + C t + K[t, t] / 2 + ... - delta`` with ``t = delta
    / omega^2``.  Setting it to zero: ``(1 - C / omega^2) delta = m + K[t,
    t] / 2 + O(delta^3)``, solved with ``t`` from the first-order step
    ``(1 - C / omega^2)^-1 m``.  A Gaussian source has ``K = 0``: one step is
    exact.  Other sources converge cubically.  Where the Jacobian ``1 - C /
    omega^2`` is close to singular (a source much larger than omega, or
    noise) it is damped to a smallest eigenvalue of
    :data:`_NEWTON_MIN_EIGEN`; the second-order term is dropped where it is
    not small against the first; steps are at most ``omega`` long.

    ``M`` holds the sums up to 2nd order at least (then the step is first
    order), 3rd order for the second-order step.  Returns ``(sx, sy,
    length, ok)``: the step (pixels), its length before clipping, and ``ok``
    False where ``I <= 0`` or the step is not finite.
    """
    flux = M[:, 0, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        ok = flux > 0
        inv = 1.0 / flux
        mx, my = M[:, 0, 1] * inv, M[:, 1, 0] * inv
        exx, exy, eyy = M[:, 0, 2] * inv, M[:, 1, 1] * inv, M[:, 2, 0] * inv
        w2 = omega**-2
        a = 1.0 - (exx - mx * mx) * w2
        b = -(exy - mx * my) * w2
        d = 1.0 - (eyy - my * my) * w2
        min_eigen = 0.5 * (a + d) - np.sqrt(0.25 * (a - d) ** 2 + b * b)
        damp = np.maximum(_NEWTON_MIN_EIGEN - min_eigen, 0.0)
        a += damp
        d += damp
        det = a * d - b * b
        sx = (d * mx - b * my) / det
        sy = (a * my - b * mx) / det
        if M.shape[1] > 3:
            # third cumulants of w I about the current centre
            kxxx = M[:, 0, 3] * inv - 3 * exx * mx + 2 * mx**3
            kxxy = M[:, 1, 2] * inv - exx * my - 2 * exy * mx + 2 * mx * mx * my
            kxyy = M[:, 2, 1] * inv - eyy * mx - 2 * exy * my + 2 * mx * my * my
            kyyy = M[:, 3, 0] * inv - 3 * eyy * my + 2 * my**3
            tx, ty = sx * w2, sy * w2
            cx = 0.5 * (kxxx * tx * tx + 2 * kxxy * tx * ty + kxyy * ty * ty)
            cy = 0.5 * (kxxy * tx * tx + 2 * kxyy * tx * ty + kyyy * ty * ty)
            qx = (d * cx - b * cy) / det
            qy = (a * cy - b * cx) / det
            use = qx * qx + qy * qy < 0.25 * (sx * sx + sy * sy)
            sx = np.where(use, sx + qx, sx)
            sy = np.where(use, sy + qy, sy)
        length = np.hypot(sx, sy)
        shrink = np.minimum(1.0, omega / length)
        sx, sy = sx * shrink, sy * shrink
        ok &= np.isfinite(sx) & np.isfinite(sy)
    return sx, sy, length, ok


def _round(v):
    return np.floor(v + 0.5).astype(np.intp)


def _distinct(values):
    """The distinct values of an array of small non-negative integers (stamp half-widths,
    batch numbers), ascending: ``np.unique``'s answer, from a count.  (numpy 2's hashed
    ``np.unique`` took 0.1-0.4 ms on a chunk's 1,300 half-widths, 5-10% of the chunk's
    measurement; the count takes microseconds.)"""
    return np.flatnonzero(np.bincount(values))


def measure_all(image, mask, variance, x, y, omega, h, *, margin, max_iter, tol, recenter, chunk_pixels):
    """Centroids and sums of objects whose input positions are on the image.

    Parameters
    ----------
    image, mask, variance : validated arrays (mask, variance may be None;
        variance may be a scalar).
    x, y, omega : (n,) arrays, pixels.
    h : (n,) int array
        Stamp half-width proper of each object; stamps are cut ``margin``
        pixels wider.
    chunk_pixels : int
        Stamp pixels held at once (bounds the memory; objects in chunks of
        about this many pixels, whatever their stamp sizes).

    Returns
    -------
    x0, y0, M, V, flags, n_iter
        Centroids, the sums ``M[n, q, p] = sum dy^q dx^p w I`` (n, 5, 5) about
        them (unnormalised weight), the variance sums ``V`` or None, flags and
        Newton steps made; the same bits whatever the BLAS thread count.
    """
    with single_blas_thread():
        return _measure_all(image, mask, variance, x, y, omega, h, margin=margin, max_iter=max_iter, tol=tol,
                            recenter=recenter, chunk_pixels=chunk_pixels)


def _measure_all(image, mask, variance, x, y, omega, h, *, margin, max_iter, tol, recenter, chunk_pixels):
    n = x.size
    x0, y0 = np.full(n, np.nan), np.full(n, np.nan)
    M = np.full((n, ORDER + 1, ORDER + 1), np.nan)
    V = None if variance is None else np.full((n, ORDER + 1, ORDER + 1), np.nan)
    flags = np.zeros(n, dtype=np.int64)
    n_iter = np.zeros(n, dtype=np.int64)
    # Sizes, then bands of rows, then columns: gathers stay close together in
    # memory whatever the catalogue order.
    order = np.lexsort((x, np.floor(y / (2 * h + 1)), h))
    pixels = np.cumsum((2 * (h[order] + margin) + 1) ** 2)
    cuts = np.flatnonzero(np.diff((pixels - 1) // chunk_pixels)) + 1
    cutters = {}
    for idx in np.split(order, cuts):
        for hb in _distinct(h[idx]):
            if hb not in cutters:
                cutters[hb] = _Stamps(image, mask, variance, int(hb) + margin)
        out = _measure_chunk(cutters, variance, x[idx], y[idx], omega[idx], h[idx],
                             max_iter, tol, recenter, margin)
        x0[idx], y0[idx], M[idx], cV, flags[idx], n_iter[idx] = out
        if V is not None:
            V[idx] = cV
    return x0, y0, M, V, flags, n_iter


class _Batch:
    """The objects of one stamp size in a chunk: their rows in the chunk,
    their stamps (kept across the centroid passes) and weight profiles."""

    def __init__(self, cutter, rows, stamps, omega):
        self.cutter, self.rows, self.stamps = cutter, rows, stamps
        self.c, self.G = _profile(omega, cutter.h)


def _measure_chunk(cutters, variance, x, y, omega, h, max_iter, tol, recenter, margin):
    """Centroid and moments of one chunk of objects, every stamp size at once.

    Returns centroid ``x0, y0``, the sums ``M`` (n, 5, 5) about it (unnormalised
    weight), the variance sums ``V`` (n, 5, 5) or None, flags and ``n_iter``.
    """
    n = x.size
    x0, y0 = x.copy(), y.copy()
    cx, cy = _round(x0), _round(y0)
    M = np.full((n, ORDER + 1, ORDER + 1), np.nan)
    flags = np.zeros(n, dtype=np.int64)
    n_iter = np.zeros(n, dtype=np.int64)
    sizes = _distinct(h)
    batch_of = np.searchsorted(sizes, h)  # the batch of each object: its size's rank
    pos = np.empty(n, dtype=np.intp)  # row of each object in its batch
    batches = []
    for b, hb in enumerate(sizes):
        rows = np.flatnonzero(batch_of == b)
        pos[rows] = np.arange(rows.size)
        cutter = cutters[hb]
        stamps, flags[rows] = cutter.cut(cx[rows], cy[rows])
        batches.append(_Batch(cutter, rows, stamps, omega[rows]))

    def evaluate(idx, order):
        """Sums up to ``order`` about the current centres of objects ``idx``."""
        members = batch_of[idx]
        for b in _distinct(members):
            batch = batches[b]
            sel = idx[members == b]
            p = pos[sel]
            # Most of the batch still active: summing every stamp is cheaper
            # than copying most of them out.
            every = p.size > 0.6 * batch.rows.size
            local = slice(None) if every else p
            rows = batch.rows[local]
            o = np.stack([cx[rows] - x0[rows], cy[rows] - y0[rows]])
            wx, wy = _weight_powers(o, batch.c[local], batch.G[local], batch.cutter.h, order)
            out = _sums(batch.stamps[local], wx, wy)
            bad = np.flatnonzero(~np.isfinite(out[:, 0, 0]))
            if bad.size:  # non-finite pixels: leave them out and flag
                k = np.arange(batch.rows.size)[local][bad]
                batch.stamps[k], fl = batch.cutter.repair(batch.stamps[k])
                flags[batch.rows[k]] |= fl
                out[bad] = _sums(batch.stamps[k], wx[bad], wy[bad])
            if every and p.size < batch.rows.size:
                out = out[p]
            M[sel, : order + 1, : order + 1] = out
        return M[idx, : order + 1, : order + 1]

    active = np.arange(n)
    # Input positions are rarely at the centroid: the first pass needs only
    # the 3rd-order sums of the Newton step.
    order = FIRST_ORDER if recenter else ORDER
    iteration = 0
    while active.size:
        Ma = evaluate(active, order)
        if not recenter:
            break
        sx, sy, length, ok = _newton_step(Ma, omega[active])
        flags[active[~ok]] |= F.NONPOSITIVE_FLUX
        moving = ok & (length >= tol)
        if iteration == max_iter:
            flags[active[moving]] |= F.CENTROID_NOT_CONVERGED
            moving[:] = False
        a = active[moving]
        nx, ny = x0[a] + sx[moving], y0[a] + sy[moving]
        far = np.hypot(nx - x[a], ny - y[a]) > _RUNAWAY * omega[a]
        if far.any():
            flags[a[far]] |= F.CENTROID_SHIFT | F.CENTROID_NOT_CONVERGED
            moving[np.flatnonzero(moving)[far]] = False
            a, nx, ny = a[~far], nx[~far], ny[~far]
        if order < ORDER:
            # Objects that stop here need their 4th-order sums at this centroid.
            redo = active[ok & ~moving]
            if redo.size:
                evaluate(redo, ORDER)
        x0[a], y0[a] = nx, ny
        n_iter[a] += 1
        # The stamps have a margin: recut only centroids that left it.
        out_ = (np.abs(nx - cx[a]) > margin + 0.5) | (np.abs(ny - cy[a]) > margin + 0.5)
        recut = a[out_]
        if recut.size:
            cx[recut], cy[recut] = _round(x0[recut]), _round(y0[recut])
            members = batch_of[recut]
            for b in _distinct(members):
                r = recut[members == b]
                batch = batches[b]
                batch.stamps[pos[r]], fl = batch.cutter.cut(cx[r], cy[r])
                flags[r] = (flags[r] & ~PIXEL_FLAGS) | fl
        active = a
        order = ORDER
        iteration += 1

    if margin:
        # EDGE means the stamp proper (half-width h about the pixel nearest
        # the centroid) crosses the edge; the margin may, its off-image pixels
        # holding zero, beyond the truncation radius anyway.
        rows_, cols_ = batches[0].cutter.image.shape
        fx, fy = _round(x0), _round(y0)
        edge = (fx < h) | (fy < h) | (fx >= cols_ - h) | (fy >= rows_ - h)
        flags = np.where(edge, flags | F.EDGE, flags & ~F.EDGE)

    V = None
    if variance is not None:
        V = np.empty((n, ORDER + 1, ORDER + 1))
        for batch in batches:
            r = batch.rows
            fl = flags[r]
            V[r] = _variance_sums(batch.cutter, variance, x0[r], y0[r], cx[r], cy[r], omega[r], fl)
            flags[r] = fl
    return x0, y0, M, V, flags, n_iter

def _variance_sums(cutter, variance, x0, y0, cx, cy, omega, flags):
    """``V[n, q, p] = sum_xy dy^q dx^p w^2 var`` over the usable pixels, for
    linear error propagation (centroid held fixed), unnormalised weight."""
    h = cutter.h
    V = np.empty((x0.size, ORDER + 1, ORDER + 1))
    if np.ndim(variance) == 0:
        # Uniform noise over a full stamp: the sums factorise into 1-D sums of
        # w^2 d^p = exp(-d^2 / omega^2) d^p, which by Poisson summation equal
        # the integrals sqrt(pi) omega (1, 0, omega^2/2, 0, 3 omega^4/4) to a
        # relative 2 exp(-pi^2 omega^2) (5e-10 at omega = 1.5).
        exact = np.flatnonzero((flags & PIXEL_FLAGS) | (omega < _ALIAS_FREE_OMEGA))
        w2 = omega**2
        a = np.sqrt(np.pi) * omega[:, None] * np.stack(
            [np.ones_like(w2), np.zeros_like(w2), w2 / 2, np.zeros_like(w2), 0.75 * w2**2], -1)
        V[:] = variance * (a[:, :, None] * a[:, None, :])
        if exact.size:
            o = np.stack([cx[exact] - x0[exact], cy[exact] - y0[exact]])
            wx, wy = _weight_powers(o, *_profile(omega[exact], h, square=True), h, ORDER)
            good = cutter.usable(cx[exact], cy[exact])
            V[exact] = _sums(variance * good.astype(np.float64), wx, wy)
        return V
    wx, wy = _weight_powers(np.stack([cx - x0, cy - y0]), *_profile(omega, h, square=True), h, ORDER)
    vs, _ = cutter.gather(variance, cutter._vwin, cx, cy, 0.0)
    vs = vs.astype(np.float64, copy=False)
    partial = np.flatnonzero(flags & PIXEL_FLAGS)
    if partial.size:
        good = cutter.usable(cx[partial], cy[partial])
        vs[partial] = np.where(good, vs[partial], 0.0)
    V[:] = _sums(vs, wx, wy)
    # A non-finite variance at a usable pixel: the error cannot be computed.
    flags[~np.isfinite(V[:, 0, 0])] |= F.NONFINITE
    return V
