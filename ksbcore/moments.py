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
about :data:`CHUNK_PIXELS` stamp pixels, whatever their stamp sizes, so that
the peak memory is about one chunk; the objects of a chunk take their Newton
steps together (:mod:`ksbcore.moment_kernels`), so the Python work per pass
does not grow with the number of objects or stamp sizes.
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

from . import arguments
from . import flags as F
from .errors import DataError
from .moment_kernels import ORDER, measure_all
from .shapes import component_shape_columns
from .tensors import QUAD_SUFFIXES, QUARTIC_SUFFIXES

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
#: Stamp pixels held at once (8 MiB of float64): objects are measured in
#: chunks of about this many stamp pixels, which bounds the memory; all
#: objects of a chunk, whatever their stamp size, iterate together.  (1 << 21
#: is no faster on 4,096 objects and doubles the peak at the largest stamps.)
CHUNK_PIXELS = 1 << 20
#: Bounded work per call: an object whose stamp side ``2 ceil(5 omega) + 1``
#: exceeds twice the image's larger side (its weight reaches past the image
#: wherever it sits) or this many pixels is flagged ``WEIGHT_TOO_LARGE`` and
#: not measured (no stamp is cut), so a chunk holds at most
#: ``max(CHUNK_PIXELS, (MAX_STAMP_SIDE + 2)**2)`` stamp pixels.  Memory
#: ceiling: the working memory of one call beyond its inputs and output table
#: stays under 64 MiB (tests/test_arguments.py checks it).
MAX_STAMP_SIDE = 1025

_PIX = u.pix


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
    M = np.full((n, ORDER + 1, ORDER + 1), np.nan)
    V = None if variance is None else np.full((n, ORDER + 1, ORDER + 1), np.nan)
    too_large &= ~off
    flags = np.where(off, F.OFF_IMAGE, 0).astype(np.int64) | np.where(too_large, F.WEIGHT_TOO_LARGE, 0)
    n_iter = np.zeros(n, dtype=np.int64)
    good = np.flatnonzero(~off & ~too_large)
    if good.size:
        gx0, gy0, gM, gV, gflags, gn = measure_all(
            image, mask, variance, x[good], y[good], omega[good], h_all[good],
            margin=STAMP_MARGIN if recenter else 0, max_iter=max_iter, tol=centroid_tol, recenter=recenter,
            chunk_pixels=CHUNK_PIXELS)
        x0[good], y0[good], M[good], flags[good], n_iter[good] = gx0, gy0, gM, gflags, gn
        if V is not None:
            V[good] = gV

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
        j2 = np.stack([M[:, 0, 2] * inv, M[:, 1, 1] * inv, M[:, 2, 0] * inv])
        J4cols = {f"j{s}": M[:, s.count("2"), s.count("1")] * inv for s in QUARTIC_SUFFIXES}
        det = j2[0] * j2[2] - j2[1] * j2[1]
        positive_definite = np.isfinite(det) & (j2[0] > 0) & (det > 0)
    measured = np.isfinite(j2[0])
    flags |= np.where(measured & ~positive_definite, F.NOT_POSITIVE_DEFINITE, 0)
    if recenter:
        shift = np.hypot(x0 - x, y0 - y) > omega
        flags |= np.where(shift, F.CENTROID_SHIFT, 0)
        x0 = np.where(positive, x0, np.nan)
        y0 = np.where(positive, y0, np.nan)
    shape = component_shape_columns(j2, np.stack(list(J4cols.values())), omega)

    cols = {
        "x": x0, "y": y0, "x_input": x, "y_input": y, "omega": omega,
        "flux": flux_raw / (2 * np.pi * omega**2),
        "j11": j2[0], "j12": j2[1], "j22": j2[2],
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

