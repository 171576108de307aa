"""Centroids and Gaussian-weighted moments to 4th order, for all objects at once.

This is the first step of RRG (section "Source Shape Characterization"):
the iterative centroid of eq:centroid and the weighted multipole moments
``I, I_ij, I_ijkl`` (eq:iij_def) about it, normalised to ``J_ij = I_ij / I``,
``J_ijkl = I_ijkl / I`` (eq:jij_def), with the normalised circular Gaussian
weight of width ``omega`` (eq:w_Gaussian).  Conventions (pixel order
``(x, y)``, e, spinors) are in :mod:`ksbcore.conventions`.

How it is fast
--------------
Every object gets a square stamp of ``(2 h + 1)^2`` pixels, ``h = ceil(k
omega)`` with ``k =`` :data:`TRUNCATION_K`, about the pixel nearest its
centroid (plus a margin of :data:`STAMP_MARGIN` pixel, so that the centroid
iterations seldom need a new cut), cut for all objects by one vectorised
gather (a strided window view indexed by integer arrays).  The Gaussian weight is separable, ``w(x, y) = w_x(x) w_y(y)``, so
all 25 sums ``sum_xy dx^p dy^q w I`` (``p, q <= 4``) of a stamp are two small
matrix products, ``W_y^T S W_x`` with ``W_x[:, p] = w_x dx^p``: batched
``matmul`` over ``(N, ny, nx)`` stamps.  Objects are processed in chunks of
:data:`CHUNK_PIXELS` stamp pixels, so that a chunk's stamps stay in cache
across the centroid iterations and the peak memory is about one chunk, not
the whole stamp array.
The centroid is found by Newton's method on eq:centroid (one step is exact for
a Gaussian), so two or three passes over the stamps suffice.

Pixels that cannot be used
--------------------------
A pixel off the image, masked (``mask`` True) or non-finite is left out of
every sum (zero weight).  Its object is still measured from the pixels that
remain, and flagged ``EDGE``, ``MASKED`` or ``NONFINITE``
(:mod:`ksbcore.flags`); all three are in ``BAD_MOMENTS``, so such an object
never passes a ``flags == 0`` or ``flags & BAD_MOMENTS == 0`` selection, yet a
user can still look at its numbers.  An object is flagged ``EDGE`` as soon as
the pixels within ``h`` of the pixel nearest its centroid cross the image
edge, even where the weight there is negligible.
"""

import math

import numpy as np
from astropy import units as u
from astropy.table import Table
from numpy.lib.stride_tricks import sliding_window_view

from . import arguments
from . import flags as F
from .errors import DataError
from .shapes import is_positive_definite, shape_columns
from .tensors import QUAD_SUFFIXES, QUARTIC_SUFFIXES, quartic_tensor

__all__ = ["measure_moments", "TRUNCATION_K", "DEFAULT_MAX_ITER", "DEFAULT_CENTROID_TOL", "CHUNK_PIXELS"]

#: Stamp half-width in units of omega: ``h = ceil(TRUNCATION_K * omega)`` pixels.
#: The measured truncation bias on e at this value is given in
#: :func:`measure_moments` (Notes) and checked by the tests.
TRUNCATION_K = 5.0
#: Maximum number of centroid updates (Newton steps) per object.
DEFAULT_MAX_ITER = 20
#: Convergence: the last centroid step is shorter than this, pixels.
DEFAULT_CENTROID_TOL = 1e-3  # pixels
#: Extra stamp half-width, pixels, when recentering: a centroid may move this
#: far from the stamp's centre pixel before its stamp is cut again.
STAMP_MARGIN = 1
#: Stamp pixels per chunk (4 MiB of float64): objects are measured in chunks
#: of ``CHUNK_PIXELS // (2h + 1)^2`` (at least 16), which bounds the memory
#: and keeps a chunk's stamps in cache across the centroid iterations.
CHUNK_PIXELS = 1 << 19
#: Bounded work per call: an object whose stamp side ``2 ceil(5 omega) + 1``
#: exceeds twice the image's larger side (its weight reaches past the image
#: wherever it sits) or this many pixels is flagged ``WEIGHT_TOO_LARGE`` and
#: not measured (no stamp is cut), so a chunk holds at most
#: ``max(CHUNK_PIXELS, (MAX_STAMP_SIDE + 2)**2)`` stamp pixels.  Memory
#: ceiling: the working memory of one call beyond its inputs and output table
#: stays under 64 MiB (33 MiB measured with tracemalloc at the largest stamp,
#: omega = 102 px; tests/test_arguments.py checks it).
MAX_STAMP_SIDE = 1025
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

_PIX = u.pix
_PIXEL_FLAGS = F.EDGE | F.MASKED | F.NONFINITE
_ORDER = 4  # moments up to 4th order: p, q = 0..4


# --------------------------------------------------------------------------
# Validation at the public boundary
# --------------------------------------------------------------------------

def _as_image(image, name):
    try:
        arr = np.asarray(image)
    except Exception:  # noqa: BLE001 - anything that is not an array
        msg = f"{name}: cannot be read as an array"
        raise DataError(msg) from None
    if arr.ndim != 2:
        msg = f"{name}: must be a 2-D array, got shape {arr.shape}"
        raise DataError(msg)
    if arr.size == 0:
        msg = f"{name}: is empty, shape {arr.shape}"
        raise DataError(msg)
    if arr.dtype.kind not in "fiub":
        msg = f"{name}: must be numeric, got dtype {arr.dtype}"
        raise DataError(msg)
    if arr.dtype.kind != "f":
        arr = arr.astype(np.float64)
    return arr


def _as_positions(x, y):
    out = []
    for name, v in (("x", x), ("y", y)):
        try:
            a = np.ma.filled(np.ma.asarray(v, dtype=np.float64), np.nan)
        except (TypeError, ValueError):
            msg = f"{name}: must be numbers (pixels), got {type(v).__name__}"
            raise DataError(msg) from None
        if a.ndim > 1:
            msg = f"{name}: must be 1-D, got shape {a.shape}"
            raise DataError(msg)
        out.append(np.atleast_1d(a))
    if out[0].shape != out[1].shape:
        msg = f"x and y: must have the same length, got {out[0].size} and {out[1].size}"
        raise DataError(msg)
    return out


def _as_omega(omega, n):
    try:
        w = np.ma.filled(np.ma.asarray(omega, dtype=np.float64), np.nan)
    except (TypeError, ValueError):
        msg = f"omega: must be a number or one number per object (pixels), got {type(omega).__name__}"
        raise DataError(msg) from None
    if w.ndim > 1 or (w.ndim == 1 and w.size != n):
        msg = f"omega: must be a scalar or have one value per object ({n}), got shape {w.shape}"
        raise DataError(msg)
    if not np.all(np.isfinite(w) & (w > 0)):
        msg = "omega: must be positive and finite (pixels)"
        raise DataError(msg)
    return np.broadcast_to(w, (n,)).copy()


def _as_variance(variance, shape):
    if variance is None:
        return None
    try:
        v = np.asarray(variance)
    except Exception:  # noqa: BLE001
        msg = "variance: cannot be read as an array"
        raise DataError(msg) from None
    if v.dtype.kind not in "fiu":
        msg = f"variance: must be numeric, got dtype {v.dtype}"
        raise DataError(msg)
    if v.ndim == 0:
        v = float(v)
        if not (math.isfinite(v) and v >= 0):
            msg = f"variance: a scalar noise variance must be finite and >= 0, got {v}"
            raise DataError(msg)
        return v
    if v.shape != shape:
        msg = f"variance: must be a scalar or have the image's shape {shape}, got {v.shape}"
        raise DataError(msg)
    if v.dtype.kind != "f":
        v = v.astype(np.float64)
    with np.errstate(invalid="ignore"):
        if np.any(v < 0):
            msg = "variance: has negative values"
            raise DataError(msg)
    return v


def _as_mask(mask, shape):
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.shape != shape:
        msg = f"mask: must have the image's shape {shape}, got {m.shape}"
        raise DataError(msg)
    if m.dtype != bool:
        if m.dtype.kind not in "iub":
            msg = f"mask: must be boolean (True = bad pixel), got dtype {m.dtype}"
            raise DataError(msg)
        m = m != 0
    return m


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
            out = win[np.clip(y0, 0, rows - m), np.clip(x0, 0, cols - m)]
            if inside.all():
                return out, inside
        else:
            out = np.empty((cx.size, m, m), dtype=arr.dtype)
        e = np.flatnonzero(~inside)
        r = y0[e, None] + np.arange(m)
        c = x0[e, None] + np.arange(m)
        valid = ((r >= 0) & (r < rows))[:, :, None] & ((c >= 0) & (c < cols))[:, None, :]
        vals = arr[np.clip(r, 0, rows - 1)[:, :, None], np.clip(c, 0, cols - 1)[:, None, :]]
        out[e] = np.where(valid, vals, fill)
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


def _measure_chunk(cutter, variance, x, y, omega, max_iter, tol, recenter, margin):
    """Centroid and moments of one chunk of objects sharing the half-width h.

    Returns centroid ``x0, y0``, the sums ``M`` (n, 5, 5) about it (unnormalised
    weight), the variance sums ``V`` (n, 5, 5) or None, flags and ``n_iter``.
    """
    h = cutter.h
    n = x.size
    x0, y0 = x.copy(), y.copy()
    cx, cy = _round(x0), _round(y0)
    stamps, flags = cutter.cut(cx, cy)
    M = np.full((n, _ORDER + 1, _ORDER + 1), np.nan)
    n_iter = np.zeros(n, dtype=np.int64)
    c, G = _profile(omega, h)

    def evaluate(idx, order):
        """Sums up to ``order`` about the current centres of objects ``idx``."""
        # Most objects still active: summing every stamp is cheaper than
        # copying most of them out.
        every = idx.size > 0.6 * n
        rows = slice(None) if every else idx
        o = np.stack([cx[rows] - x0[rows], cy[rows] - y0[rows]])
        wx, wy = _weight_powers(o, c[rows], G[rows], h, order)
        out = _sums(stamps[rows], wx, wy)
        bad = np.flatnonzero(~np.isfinite(out[:, 0, 0]))
        if bad.size:  # non-finite pixels: leave them out and flag
            k = np.arange(n)[rows][bad]
            stamps[k], fl = cutter.repair(stamps[k])
            flags[k] |= fl
            out[bad] = _sums(stamps[k], wx[bad], wy[bad])
        if every and idx.size < n:
            out = out[idx]
        M[idx, : order + 1, : order + 1] = out
        return out

    active = np.arange(n)
    # Input positions are rarely at the centroid: the first pass needs only
    # the 3rd-order sums of the Newton step.
    order = FIRST_ORDER if recenter else _ORDER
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
        if order < _ORDER:
            # Objects that stop here need their 4th-order sums at this centroid.
            redo = active[ok & ~moving]
            if redo.size:
                evaluate(redo, _ORDER)
        x0[a], y0[a] = nx, ny
        n_iter[a] += 1
        # The stamps have a margin: recut only centroids that left it.
        out_ = (np.abs(nx - cx[a]) > margin + 0.5) | (np.abs(ny - cy[a]) > margin + 0.5)
        recut = a[out_]
        if recut.size:
            cx[recut], cy[recut] = _round(x0[recut]), _round(y0[recut])
            stamps[recut], fl = cutter.cut(cx[recut], cy[recut])
            flags[recut] = (flags[recut] & ~_PIXEL_FLAGS) | fl
        active = a
        order = _ORDER
        iteration += 1

    if margin:
        # EDGE means the stamp proper (half-width h - margin about the pixel
        # nearest the centroid) crosses the edge; the margin may, its
        # off-image pixels holding zero, beyond the truncation radius anyway.
        inner = h - margin
        rows, cols = cutter.image.shape
        fx, fy = _round(x0), _round(y0)
        edge = (fx < inner) | (fy < inner) | (fx >= cols - inner) | (fy >= rows - inner)
        flags = np.where(edge, flags | F.EDGE, flags & ~F.EDGE)

    V = None
    if variance is not None:
        V = _variance_sums(cutter, variance, x0, y0, cx, cy, omega, flags)
    return x0, y0, M, V, flags, n_iter


def _variance_sums(cutter, variance, x0, y0, cx, cy, omega, flags):
    """``V[n, q, p] = sum_xy dy^q dx^p w^2 var`` over the usable pixels, for
    linear error propagation (centroid held fixed), unnormalised weight."""
    h = cutter.h
    V = np.empty((x0.size, _ORDER + 1, _ORDER + 1))
    if np.ndim(variance) == 0:
        # Uniform noise over a full stamp: the sums factorise into 1-D sums of
        # w^2 d^p = exp(-d^2 / omega^2) d^p, which by Poisson summation equal
        # the integrals sqrt(pi) omega (1, 0, omega^2/2, 0, 3 omega^4/4) to a
        # relative 2 exp(-pi^2 omega^2) (5e-10 at omega = 1.5).
        exact = np.flatnonzero((flags & _PIXEL_FLAGS) | (omega < _ALIAS_FREE_OMEGA))
        w2 = omega**2
        a = np.sqrt(np.pi) * omega[:, None] * np.stack(
            [np.ones_like(w2), np.zeros_like(w2), w2 / 2, np.zeros_like(w2), 0.75 * w2**2], -1)
        V[:] = variance * (a[:, :, None] * a[:, None, :])
        if exact.size:
            o = np.stack([cx[exact] - x0[exact], cy[exact] - y0[exact]])
            wx, wy = _weight_powers(o, *_profile(omega[exact], h, square=True), h, _ORDER)
            good = cutter.usable(cx[exact], cy[exact])
            V[exact] = _sums(variance * good.astype(np.float64), wx, wy)
        return V
    wx, wy = _weight_powers(np.stack([cx - x0, cy - y0]), *_profile(omega, h, square=True), h, _ORDER)
    vs, _ = cutter.gather(variance, cutter._vwin, cx, cy, 0.0)
    vs = vs.astype(np.float64, copy=False)
    partial = np.flatnonzero(flags & _PIXEL_FLAGS)
    if partial.size:
        good = cutter.usable(cx[partial], cy[partial])
        vs[partial] = np.where(good, vs[partial], 0.0)
    V[:] = _sums(vs, wx, wy)
    # A non-finite variance at a usable pixel: the error cannot be computed.
    flags[~np.isfinite(V[:, 0, 0])] |= F.NONFINITE
    return V


# --------------------------------------------------------------------------
# Public function
# --------------------------------------------------------------------------

def measure_moments(image, x, y, omega, *, variance=None, mask=None, stamp_radius=None,
                    max_iter=DEFAULT_MAX_ITER, centroid_tol=DEFAULT_CENTROID_TOL, recenter=True):
    r"""Centroids and Gaussian-weighted moments to 4th order of many objects.

    For each object: the centroid solving eq:centroid with the normalised
    circular Gaussian weight of width ``omega`` (eq:w_Gaussian), found by
    Newton iterations from the input position; then, about that centroid, the
    weighted flux and moments (eq:iij_def) normalised by the flux
    (eq:jij_def), and the shape quantities of section "rotations".

    Parameters
    ----------
    image : (ny, nx) array_like
        Image, in pixel values (e.g. counts).  Indexed ``image[y, x]``; pixel
        centres at integer ``(x, y)`` (:mod:`ksbcore.conventions`).
    x, y : (N,) array_like
        Starting positions, 0-based pixels, in pixel order ``(x, y)`` (column,
        row), not numpy axis order.
    omega : float or (N,) array_like
        Weight width, pixels, positive and finite.
    variance : float or (ny, nx) array_like, optional
        Pixel noise variance (image units squared): one number for uniform
        noise or a map like ``image``.  When given, ``flux_err``, ``e1_err``
        and ``e2_err`` are returned.
    mask : (ny, nx) array_like of bool, optional
        True where a pixel is bad; such pixels are left out (flag ``MASKED``).
        A masked ``image`` (or ``variance``) adds its own mask to this one.
        Positions and widths may be :class:`astropy.units.Quantity` in pixels
        (angles are refused: the pixel scale is the caller's to apply);
        strings, booleans and arrays of unequal lengths are refused
        (:mod:`ksbcore.arguments`).
    stamp_radius : int, optional
        Stamp half-width ``h``, pixels, for every object (stamps are
        ``(2h+1)^2``, plus a margin of :data:`STAMP_MARGIN` pixel on each
        side when recentering).  Default ``ceil(TRUNCATION_K * omega)`` per
        object.
    max_iter : int, optional
        Maximum number of centroid updates (default 20).
    centroid_tol : float, optional
        The centroid has converged when the next step would be shorter than
        this, pixels (default 1e-3).
    recenter : bool, optional
        If False, measure about the input positions (no iteration, no centroid
        flags).

    Returns
    -------
    astropy.table.Table
        One row per input object, in input order:

        ``x, y``
            Centroid (eq:centroid), pixels; NaN if ``OFF_IMAGE`` or, when
            recentering, ``NONPOSITIVE_FLUX``.
        ``x_input, y_input``
            The positions given, pixels.
        ``omega``
            Weight width used, pixels.
        ``flux``
            Weighted flux ``I`` of eq:iij_def with the normalised weight of
            eq:w_Gaussian (image units; for a Gaussian of total flux ``F`` and
            width ``sigma``, ``I = F / (2 pi (sigma^2 + omega^2))``).
        ``j11, j12, j22``
            ``J_ij`` (eq:jij_def), pixels^2.
        ``j1111, j1112, j1122, j1222, j2222``
            ``J_ijkl``, pixels^4.
        ``d2, e1, e2``
            eq:d_def (pixels^2) and eq:epsilon_def.
        ``lam, mu1, mu2, nu1, nu2``
            Spinors of section "rotations", normalised by ``2 d^2 omega^2``
            with this omega (:func:`ksbcore.shapes.spinors`).
        ``flux_err, e1_err, e2_err``
            Only with ``variance``: 1-sigma errors by linear propagation of the
            pixel noise with the centroid held fixed.
        ``n_iter``
            Centroid updates made.
        ``flags``
            Bits of :mod:`ksbcore.flags` (0 = good).

        Every value that could not be computed is NaN: all of them for
        ``OFF_IMAGE`` and ``WEIGHT_TOO_LARGE`` (see :data:`MAX_STAMP_SIDE`); ``x, y`` (when recentering), the moments and shapes for
        ``NONPOSITIVE_FLUX``.  Objects flagged ``EDGE``, ``MASKED`` or
        ``NONFINITE`` are measured from their usable pixels (see the module
        docstring); ``CENTROID_NOT_CONVERGED`` and ``CENTROID_SHIFT`` objects
        hold the moments about their last centroid; ``NOT_POSITIVE_DEFINITE``
        objects hold their (noisy) moments.  All of these bits are in
        :data:`ksbcore.flags.BAD_MOMENTS`.

    Raises
    ------
    DataError
        Image not 2-D numeric, ``x`` and ``y`` of different lengths, ``omega``
        not positive and finite or of the wrong length, ``variance`` or
        ``mask`` of the wrong shape, negative variance, bad keyword values.

    Notes
    -----
    Centroid (eq:centroid) and moments (eq:iij_def, eq:jij_def):

    .. math::
        \sum_{x} (x_i - x^0_i)\, w(x - x^0)\, I(x) = 0, \quad
        w(\theta) = \frac{e^{-\theta^2 / 2\omega^2}}{2 \pi \omega^2},\quad
        J_{ij} = \frac{\sum \theta_i \theta_j w I}{\sum w I},\;
        J_{ijkl} = \frac{\sum \theta_i \theta_j \theta_k \theta_l w I}{\sum w I}

    with ``theta = x - x^0`` and sums over pixel centres (one pixel = one
    unit of area).  Pixels are not rectified: negative (noise) values count
    as they are.

    Truncation: the stamp holds every pixel within ``h = ceil(5 omega)`` of
    the pixel nearest the centroid along x and y, i.e. everything within
    ``5 omega`` of the centroid (the margin of :data:`STAMP_MARGIN` only
    adds pixels).  Measured with the stamp proper against a ``12 omega``
    stamp on 400 elliptical Gaussians (sigma 0.5-20 px, |e| <= 0.8, omega
    1.5-4 px, random sub-pixel centres; ``python benchmarks/moments.py``
    prints it), the bias it puts on e is at most 8e-7 (on ``J_11`` 5e-6
    relative, on ``J_1111`` 5e-5 relative, on lambda 1.2e-4); at ``4 omega``
    it would be 9e-5 on e, at ``4.5 omega`` 9e-6.  The largest biases are for
    sources much larger than omega.

    Centroid: second-order Newton steps (:func:`_newton_step`) until a step
    is shorter than ``centroid_tol``; the moments are those about the last
    centre, so the centroid is good to about ``centroid_tol``.  The default
    1e-3 px is below the noise of any measured centroid (~0.002 px for a
    star at S/N 1000, 0.06 px for the S/N 15-100 galaxies of
    ``benchmarks/moments.py``), and there changes e by at most 1.3e-4, 1/250
    of its noise (1.5e-5 at 1e-4 px, for ~10 % more time).  Gaussian sources
    converge to 1e-9 px regardless, since one step is exact for them.

    Errors (centroid fixed): with ``T = I_11 + I_22``,

    .. math::
        \frac{\partial e_1}{\partial I_p} = w_p\frac{(x^2 - y^2) - e_1 (x^2 + y^2)}{T},\;
        \frac{\partial e_2}{\partial I_p} = w_p\frac{2 x y - e_2 (x^2 + y^2)}{T},\;
        \sigma^2_{e} = \sum_p \left(\frac{\partial e}{\partial I_p}\right)^2 \mathrm{var}_p

    which need only the sums ``sum w^2 var dx^p dy^q``; for a scalar
    variance these factorise into 1-D sums, which for ``omega >= 1.5`` px are
    the continuum integrals (Poisson summation, relative error < 5e-10), and
    no stamps are read.

    Examples
    --------
    A round Gaussian of width 2 px measured with omega = 2 px has
    ``J = (sigma^-2 + omega^-2)^-1 = 2`` pixels^2:

    >>> import numpy as np
    >>> yy, xx = np.mgrid[:64, :64]
    >>> img = 1000 * np.exp(-((xx - 30.3) ** 2 + (yy - 31.6) ** 2) / (2 * 2.0**2))
    >>> t = measure_moments(img, [30.0], [32.0], 2.0)
    >>> print(f"{t['x'][0]:.6f} {t['y'][0]:.6f} {t['j11'][0]:.6f} {t['e1'][0]:.6f} {t['flags'][0]}")
    30.300000 31.600000 2.000000 0.000000 0
    """
    image, mask, variance = arguments.image_inputs(image, mask, variance)
    x, y = arguments.pixels(x, "x"), arguments.pixels(y, "y")
    omega = arguments.pixels(omega, "omega")
    image = _as_image(image, "image")
    x, y = _as_positions(x, y)
    n = x.size
    omega = _as_omega(omega, n)
    variance = _as_variance(variance, image.shape)
    mask = _as_mask(mask, image.shape)
    max_iter = _as_count(max_iter, "max_iter")
    centroid_tol = _as_positive(centroid_tol, "centroid_tol")
    if stamp_radius is None:
        h_wanted = np.ceil(TRUNCATION_K * omega)
    else:
        h_wanted = np.full(n, float(_as_count(stamp_radius, "stamp_radius", minimum=1)))

    rows, cols = image.shape
    # Bounded work: a stamp wider than the image is never cut (see MAX_STAMP_SIDE).
    too_large = 2 * h_wanted + 1 > min(2 * max(rows, cols) + 1, MAX_STAMP_SIDE)
    h_all = np.where(too_large, 0, h_wanted).astype(np.intp)
    with np.errstate(invalid="ignore"):
        off = ~(np.isfinite(x) & np.isfinite(y) & (x >= -0.5) & (x < cols - 0.5)
                & (y >= -0.5) & (y < rows - 0.5))

    x0 = np.full(n, np.nan)
    y0 = np.full(n, np.nan)
    M = np.full((n, _ORDER + 1, _ORDER + 1), np.nan)
    V = None if variance is None else np.full((n, _ORDER + 1, _ORDER + 1), np.nan)
    too_large &= ~off
    flags = np.where(off, F.OFF_IMAGE, 0).astype(np.int64) | np.where(too_large, F.WEIGHT_TOO_LARGE, 0)
    n_iter = np.zeros(n, dtype=np.int64)

    good = np.flatnonzero(~off & ~too_large)
    for h in np.unique(h_all[good]):
        group = good[h_all[good] == h]
        # Bands of rows, then columns: a chunk's gathers stay close together
        # in memory whatever the catalogue order.
        group = group[np.lexsort((x[group], np.floor(y[group] / (2 * h + 1))))]
        margin = STAMP_MARGIN if recenter else 0
        cutter = _Stamps(image, mask, variance, int(h) + margin)
        step = max(1 if cutter.m**2 > CHUNK_PIXELS else 16, CHUNK_PIXELS // cutter.m**2)
        for start in range(0, group.size, step):
            idx = group[start:start + step]
            cx0, cy0, cM, cV, cflags, cn = _measure_chunk(
                cutter, variance, x[idx], y[idx], omega[idx], max_iter, centroid_tol, recenter, margin)
            x0[idx], y0[idx], M[idx], flags[idx], n_iter[idx] = cx0, cy0, cM, cflags, cn
            if V is not None:
                V[idx] = cV

    with np.errstate(over="ignore"):  # omega^2 of an absurd omega (WEIGHT_TOO_LARGE, all NaN anyway)
        return _table(x, y, omega, x0, y0, M, V, flags, n_iter, recenter)


def _as_count(value, name, minimum=0):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        msg = f"{name}: must be an integer >= {minimum}, got {value!r}"
        raise DataError(msg)
    return int(value)


def _as_positive(value, name):
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = float("nan")
    if not (math.isfinite(v) and v > 0):
        msg = f"{name}: must be a positive finite number, got {value!r}"
        raise DataError(msg)
    return v


def _table(x, y, omega, x0, y0, M, V, flags, n_iter, recenter):
    """The output table from the raw sums (see :func:`measure_moments`)."""
    flux_raw = M[:, 0, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        positive = flux_raw > 0
        flags = flags | np.where(np.isfinite(flux_raw) & ~positive, F.NONPOSITIVE_FLUX, 0)
        inv = np.where(positive, 1.0 / np.where(positive, flux_raw, 1.0), np.nan)
        J = np.empty((x.size, 2, 2))
        J[:, 0, 0] = M[:, 0, 2] * inv
        J[:, 0, 1] = J[:, 1, 0] = M[:, 1, 1] * inv
        J[:, 1, 1] = M[:, 2, 0] * inv
        J4cols = {f"j{s}": M[:, s.count("2"), s.count("1")] * inv for s in QUARTIC_SUFFIXES}
    measured = np.isfinite(J[:, 0, 0])
    flags |= np.where(measured & ~is_positive_definite(J), F.NOT_POSITIVE_DEFINITE, 0)
    if recenter:
        shift = np.hypot(x0 - x, y0 - y) > omega
        flags |= np.where(shift, F.CENTROID_SHIFT, 0)
        x0 = np.where(positive, x0, np.nan)
        y0 = np.where(positive, y0, np.nan)
    J4 = quartic_tensor(J4cols, "j")
    shape = shape_columns(J, J4, omega)

    cols = {
        "x": x0, "y": y0, "x_input": x, "y_input": y, "omega": omega,
        "flux": flux_raw / (2 * np.pi * omega**2),
        "j11": J[:, 0, 0], "j12": J[:, 0, 1], "j22": J[:, 1, 1],
        **J4cols,
        **shape,
    }
    units = {"x": _PIX, "y": _PIX, "x_input": _PIX, "y_input": _PIX, "omega": _PIX,
             "d2": _PIX**2, **{f"j{s}": _PIX**2 for s in QUAD_SUFFIXES},
             **{f"j{s}": _PIX**4 for s in QUARTIC_SUFFIXES}}
    if V is not None:
        e1, e2 = shape["e1"], shape["e2"]
        with np.errstate(invalid="ignore", divide="ignore"):
            trace2 = (M[:, 0, 2] + M[:, 2, 0]) ** 2
            var1 = ((1 - e1) ** 2 * V[:, 0, 4] - 2 * (1 - e1) * (1 + e1) * V[:, 2, 2]
                    + (1 + e1) ** 2 * V[:, 4, 0]) / trace2
            var2 = (4 * V[:, 2, 2] - 4 * e2 * (V[:, 1, 3] + V[:, 3, 1])
                    + e2**2 * (V[:, 0, 4] + 2 * V[:, 2, 2] + V[:, 4, 0])) / trace2
            cols["flux_err"] = np.sqrt(V[:, 0, 0]) / (2 * np.pi * omega**2)
            cols["e1_err"] = np.sqrt(var1)
            cols["e2_err"] = np.sqrt(var2)
    cols["n_iter"] = n_iter
    cols["flags"] = flags
    table = Table(cols, copy=False)
    for name, unit in units.items():
        table[name].unit = unit
    table.meta["truncation_k"] = TRUNCATION_K
    return table

