"""WFPC2 camera distortion: the published solutions (part of :mod:`ksbcore.wfpc2`).

See :mod:`ksbcore.wfpc2` for the solutions, their sources and conventions;
import the functions from there.
"""

from functools import lru_cache

import numpy as np

from . import arguments
from .errors import DataError
from .wfpc2_geometry import CHIP_CENTER, CHIPS

# --------------------------------------------------------------------------
# Distortion coefficients (transcribed; see module docstring for sources)
# --------------------------------------------------------------------------

# Monomial exponents (p, q) of x^p y^q in the drizzle order
# 1, x, y, x^2, xy, y^2, x^3, x^2 y, x y^2, y^3 (drizzle_coefficients_format.txt).
_EXPONENTS = ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2), (3, 0), (2, 1), (1, 2), (0, 3))

# Trauger files: rows (A, B, C), x polynomial then y polynomial.  The three WF
# files are identical (wf2-, wf3-, wf4-trauger.txt).
_TRAUGER_WF = (
    ((0.0, 0.0, 0.0), (9.913114e-1, -6.963298e-2, 1.496512e-2),
     (2.521394e-4, -4.729279e-5, 5.016880e-5), (-1.254645e-6, -4.591260e-7, 1.117014e-6),
     (-1.631106e-6, 3.160459e-7, -1.615530e-7), (3.433620e-7, -7.827708e-7, 5.516102e-7),
     (-3.989253e-8, -4.292174e-8, 3.212633e-8), (0.0, 0.0, 0.0),
     (-3.987190e-8, -4.284113e-8, 3.202940e-8), (0.0, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (2.521394e-4, -4.729279e-5, 5.016880e-5),
     (9.913114e-1, -6.963298e-2, 1.496512e-2), (3.433620e-7, -7.827708e-7, 5.516102e-7),
     (-1.631106e-6, 3.160459e-7, -1.615530e-7), (-1.254645e-6, -4.591260e-7, 1.117014e-6),
     (0.0, 0.0, 0.0), (-3.987190e-8, -4.284113e-8, 3.202940e-8),
     (0.0, 0.0, 0.0), (-3.989253e-8, -4.292174e-8, 3.212633e-8)),
)
_TRAUGER_PC = (
    ((0.0, 0.0, 0.0), (9.911256e-1, -7.092940e-2, 1.649340e-2),
     (8.572069e-4, -8.436733e-5, -3.240028e-5), (-1.257008e-6, -1.247533e-6, 2.328061e-6),
     (-1.799546e-7, 8.286668e-8, 5.469528e-7), (-1.097888e-6, -1.326157e-6, 1.593201e-6),
     (-4.117087e-8, -4.547278e-8, 3.914136e-8), (0.0, 0.0, 0.0),
     (-4.117416e-8, -4.525785e-8, 3.829853e-8), (0.0, 0.0, 0.0)),
    ((0.0, 0.0, 0.0), (8.572069e-4, -8.436733e-5, -3.240028e-5),
     (9.911256e-1, -7.092940e-2, 1.649340e-2), (-1.097888e-6, -1.326157e-6, 1.593201e-6),
     (-1.799546e-7, 8.286668e-8, 5.469528e-7), (-1.257008e-6, -1.247533e-6, 2.328061e-6),
     (0.0, 0.0, 0.0), (-4.117416e-8, -4.525785e-8, 3.829853e-8),
     (0.0, 0.0, 0.0), (-4.117087e-8, -4.547278e-8, 3.914136e-8)),
)

# Instrument Handbook cubic (pc1-cubic.txt, wf2-cubic.txt, ...), x then y
# coefficients, drizzle order, in PC1 metachip pixels.
_CUBIC = {
    1: ((354.356, 1.00021, 9.79758e-4, 9.84222e-8, -6.31327e-9,
         -7.19983e-7, -3.73922e-8, 6.66101e-10, -3.51470e-8, -2.55003e-9),
        (343.646, 1.00544e-3, 0.999786, -5.80870e-7, -5.07221e-7,
         3.41574e-7, -1.08091e-9, -3.4207e-8, 1.17819e-9, -4.48966e-8)),
    2: ((-812.003, 1.95172e-2, -2.18805, -1.51015e-6, 5.06693e-6,
         1.04063e-6, -4.55094e-10, 7.50249e-8, -1.51652e-9, 7.34568e-8),
        (766.592, 2.18607, 2.02006e-2, -3.79469e-6, -2.99518e-6,
         1.05789e-7, -7.47857e-8, -1.67666e-9, -7.55302e-8, 3.02579e-10)),
    3: ((-807.068, -2.18757, -8.51284e-3, -3.21458e-7, 2.77459e-6,
         -2.06874e-6, 7.39223e-8, -1.18833e-9, 7.73056e-8, -3.72971e-10),
        (-771.489, 7.40319e-3, -2.18554, -1.49841e-6, 2.96650e-6,
         -2.02756e-7, -1.45720e-9, 7.72421e-8, 8.52633e-10, 7.68023e-8)),
    4: ((772.904, 1.37619e-2, 2.18899, 1.33326e-6, -4.00828e-6,
         -5.71282e-7, -2.00520e-9, -7.86673e-8, -3.37491e-9, -7.81490e-8),
        (-774.638, -2.18688, 1.29831e-2, 1.30814e-6, 2.01760e-6,
         -8.47656e-7, 7.70408e-8, -1.68514e-9, 7.75257e-8, -3.69210e-10)),
}

# Anderson & King (2003) F555W: corrections (pixels) on the terms
# xt, yt, xt^2, xt yt, yt^2, xt^3, xt^2 yt, xt yt^2, yt^3 with
# xt = (x - 424)/375 (0-based); (A for x, B for y) per chip.
_ANDERSON_KING = {
    1: ((0.000, 0.000, -0.525, -0.268, -0.249, -1.902, 0.024, -1.890, -0.004),
        (0.418, -0.016, -0.280, -0.292, -0.470, -0.011, -1.907, 0.022, -1.923)),
    2: ((0.000, 0.000, -0.624, -0.411, -0.092, -1.762, 0.016, -1.825, 0.010),
        (0.051, -0.015, -0.038, -0.568, -0.444, 0.003, -1.832, 0.011, -1.730)),
    3: ((0.000, 0.000, -0.349, -0.353, 0.009, -1.791, 0.006, -1.841, 0.021),
        (-0.028, -0.036, -0.027, -0.423, -0.373, 0.004, -1.848, 0.006, -1.788)),
    4: ((0.000, 0.000, -0.489, -0.391, -0.066, -1.821, 0.022, -1.875, -0.006),
        (0.070, 0.059, -0.050, -0.485, -0.406, -0.015, -1.890, 0.022, -1.821)),
}
_AK_CENTER = 424.0  # 0-based pixel of xt = 0
_AK_NORM = 375.0  # pixels per unit xt

# IDCTAB sad1946fu, FORWARD, F814W: SCALE (arcsec/px), CX and CY in the table
# order CX10 CX11 CX20 CX21 CX22 CX30 CX31 CX32 CX33, where CXij multiplies
# dx^j dy^(i-j), dx = x - XREF; XREF = YREF = 425 (1-based) = 424 (0-based).
_IDCTAB_F814W = {
    1: (0.045549,
        (5e-06, 1.0, -1.7984e-06, -1.8765e-06, -3.7389e-06, 7.582e-11, -3.592e-08, 9.4775e-11, -3.5844e-08),
        (1.0001, 0.0011409, -3.3053e-06, -2.168e-06, -1.9974e-06, -3.6337e-08, 2.6537e-10, -3.6242e-08, -2.085e-10)),
    2: (0.099626,
        (-2.4e-05, 1.0, -6.5394e-07, -2.893e-06, -4.5207e-06, 3.0328e-10, -3.4232e-08, 5.1178e-10, -3.3531e-08),
        (0.9999, 0.00013061, -3.1204e-06, -4.0231e-06, -2.2746e-07, -3.2886e-08, 3.2223e-10, -3.4289e-08, 5.6864e-11)),
    3: (0.099606,
        (-2.9e-05, 1.0, 6.3979e-08, -2.5947e-06, -2.4454e-06, 3.4122e-10, -3.4539e-08, 9.4784e-11, -3.4217e-08),
        (1.0, -9.8635e-05, -2.6374e-06, -2.8506e-06, -1.2796e-07, -3.4103e-08, 1.7061e-10, -3.4767e-08, 5.687e-11)),
    4: (0.099654,
        (-2.7e-05, 1.0, -4.1939e-07, -2.8717e-06, -3.5115e-06, -1.1632e-25, -3.5124e-08, 3.2224e-10, -3.4726e-08),
        (1.0002, 0.00017593, -2.9002e-06, -3.4475e-06, -3.9096e-07, -3.4821e-08, 5.4971e-10, -3.5219e-08, -2.4642e-10)),
}
_IDCTAB_REF = 424.0  # 0-based
# (i, j) of CX10 ... CX33 -> exponents (p, q) of dx^p dy^q = (j, i - j)
_IDCTAB_EXPONENTS = tuple((j, i - j) for i in (1, 2, 3) for j in range(i + 1))

# drizzle "align=corner": offsets from the physical array centre,
# 400.5 (1-based) = 399.5 (0-based).
_DRIZZLE_CENTER = 399.5

SOLUTIONS = ("trauger", "cubic", "anderson_king", "idctab")
DEFAULT_SOLUTION = "trauger"

#: Effective wavelength for the colour-dependent Trauger solution, nm.  800 nm
#: is the centre of WFPC2 F814W (pivot ~ 800 nm), the filter of the Survey
#: Strip galaxies and the globular-cluster stars; the reference PSF figures
#: use the same wavelength, so simulated PSFs and distortion agree.
DEFAULT_WAVELENGTH_NM = 800.0

_LINEAR_MODES = ("full", "similarity")


def mgf2_index(wavelength_nm):
    """Refractive index of MgF2 (the WFPC2 flat-fielder glass).

    .. math::
        n^2 = 1 + \\frac{2.590355\\times10^{10}}{5.312993\\times10^{10} - s^2}
              + \\frac{4.4543708\\times10^{9}}{11.17083\\times10^{9} - s^2}
              + \\frac{4.0838897\\times10^{5}}{1.766361\\times10^{5} - s^2},
        \\quad s = 10^7 / \\lambda[\\mathrm{nm}]\\ (\\mathrm{cm}^{-1}),

    the formula the drizzle "trauger" coefficients are defined with (reference
    README).  ``mgf2_index(800) = 1.3750``.

    Parameters
    ----------
    wavelength_nm : float or array_like
        Vacuum wavelength, nm.
    """
    s2 = (1e7 / np.asarray(wavelength_nm, dtype=float)) ** 2
    n2 = (1.0 + 2.590355e10 / (5.312993e10 - s2) + 4.4543708e9 / (11.17083e9 - s2)
          + 4.0838897e5 / (1.766361e5 - s2))
    return np.sqrt(n2)


# --------------------------------------------------------------------------
# Polynomial machinery
# --------------------------------------------------------------------------

class _Polynomial:
    """A 2-D polynomial ``P(x') = identity * x' + sum c_pq u^p v^q`` with
    ``u = (x' - x0)/s``, ``v = (y' - y0)/s``, in 0-based raw pixels."""

    def __init__(self, exponents, cx, cy, origin, scale=1.0, identity=False, out_scale=1.0):
        self.exponents = np.asarray(exponents, dtype=int)
        self.cx = np.asarray(cx, dtype=float) * out_scale
        self.cy = np.asarray(cy, dtype=float) * out_scale
        self.origin = np.asarray(origin, dtype=float)
        self.scale = float(scale)
        self.identity = identity

    def _powers(self, x, y):
        """Lists ``[u^0, u^1, ...]`` and ``[v^0, ...]`` up to the top degree."""
        u = (x - self.origin[0]) / self.scale
        v = (y - self.origin[1]) / self.scale
        upow, vpow = [np.ones_like(u)], [np.ones_like(v)]
        for _ in range(int(self.exponents.max())):
            upow.append(upow[-1] * u)
            vpow.append(vpow[-1] * v)
        return upow, vpow

    def value(self, x, y):
        upow, vpow = self._powers(x, y)
        px = x.copy() if self.identity else np.zeros_like(x)
        py = y.copy() if self.identity else np.zeros_like(y)
        # one pass per term (10 at most), each over all positions
        for (p, q), ax, ay in zip(self.exponents, self.cx, self.cy):
            m = upow[p] * vpow[q]
            px += ax * m
            py += ay * m
        return np.stack([px, py], -1)

    def jacobian(self, x, y):
        """``J[..., i, j] = dP_i / dx'_j`` from the analytic derivatives
        ``d(u^p v^q)/dx' = p u^(p-1) v^q / s`` and ``d/dy' = q u^p v^(q-1) / s``."""
        upow, vpow = self._powers(x, y)
        jac = np.zeros(x.shape + (2, 2))
        if self.identity:
            jac[..., 0, 0] = jac[..., 1, 1] = 1.0
        for (p, q), ax, ay in zip(self.exponents, self.cx, self.cy):
            if p > 0:
                du = p * upow[p - 1] * vpow[q] / self.scale
                jac[..., 0, 0] += ax * du
                jac[..., 1, 0] += ay * du
            if q > 0:
                dv = q * upow[p] * vpow[q - 1] / self.scale
                jac[..., 0, 1] += ax * dv
                jac[..., 1, 1] += ay * dv
        return jac


def _check_solution(solution):
    if solution not in SOLUTIONS:
        msg = f"solution={solution!r}: unknown WFPC2 distortion solution; choose one of {SOLUTIONS}"
        raise DataError(msg)


def _check_chip(chip):
    chips = np.unique(np.asarray(chip))
    bad = [c for c in chips.tolist() if c not in CHIPS]
    if bad:
        msg = f"chip={bad[0]!r}: not a WFPC2 chip; chips are 1 (PC1), 2, 3, 4 (WF2-WF4)"
        raise DataError(msg)


@lru_cache(maxsize=64)
def distortion_polynomial(chip, solution=DEFAULT_SOLUTION, wavelength_nm=DEFAULT_WAVELENGTH_NM):
    """The raw published polynomial of one chip, before the linear part is removed.

    Parameters
    ----------
    chip : int
        1 (PC1) to 4 (WF4).
    solution : str
        One of :data:`SOLUTIONS`.
    wavelength_nm : float
        Effective wavelength, nm; used by ``"trauger"`` only.

    Returns
    -------
    object with ``value(x, y)`` -> ``(..., 2)`` and ``jacobian(x, y)`` ->
    ``(..., 2, 2)`` in the solution's own output frame (chip pixels for
    trauger and anderson_king, PC metachip pixels for cubic, arcsec for idctab),
    as functions of 0-based raw chip pixels.
    """
    _check_solution(solution)
    _check_chip(chip)
    chip = int(chip)
    if solution == "trauger":
        rows = np.asarray(_TRAUGER_PC if chip == 1 else _TRAUGER_WF, dtype=float)
        dn = float(mgf2_index(wavelength_nm)) - 1.5
        coef = rows[..., 0] + rows[..., 1] * dn + rows[..., 2] * dn**2
        return _Polynomial(_EXPONENTS, coef[0], coef[1], (_DRIZZLE_CENTER, _DRIZZLE_CENTER))
    if solution == "cubic":
        cx, cy = _CUBIC[chip]
        return _Polynomial(_EXPONENTS, cx, cy, (_DRIZZLE_CENTER, _DRIZZLE_CENTER))
    if solution == "anderson_king":
        ax, ay = _ANDERSON_KING[chip]
        return _Polynomial(_EXPONENTS[1:], ax, ay, (_AK_CENTER, _AK_CENTER),
                           scale=_AK_NORM, identity=True)
    scale, cx, cy = _IDCTAB_F814W[chip]
    return _Polynomial(_IDCTAB_EXPONENTS, cx, cy, (_IDCTAB_REF, _IDCTAB_REF), out_scale=scale)


def _similarity(L):
    """The scale-and-rotation part of a 2x2 matrix, ``[[a, -b], [b, a]]``."""
    a = 0.5 * (L[0, 0] + L[1, 1])
    b = 0.5 * (L[1, 0] - L[0, 1])
    return np.array([[a, -b], [b, a]])


@lru_cache(maxsize=64)
def _frame(chip, solution, wavelength_nm, linear):
    """``(poly, P(c), L^-1)`` for the chip centre ``c``."""
    if linear not in _LINEAR_MODES:
        msg = f"linear={linear!r}: choose one of {_LINEAR_MODES}"
        raise DataError(msg)
    poly = distortion_polynomial(chip, solution, wavelength_nm)
    cx, cy = np.array([CHIP_CENTER[0]]), np.array([CHIP_CENTER[1]])
    L = linear_part(chip, solution, wavelength_nm)
    if linear == "similarity":
        L = _similarity(L)
    return poly, poly.value(cx, cy)[0], np.linalg.inv(L)


def linear_part(chip, solution=DEFAULT_SOLUTION, wavelength_nm=DEFAULT_WAVELENGTH_NM):
    """The Jacobian ``L = dP/dx'`` of the raw polynomial at the chip centre.

    This is the frame change (scale, rotation, and the small uniform skew a
    solution carries) that :func:`corrected_position` removes.  For the
    Trauger WF solution at 800 nm it is ``[[1.00024, 2.59e-4], [2.59e-4,
    1.00024]]``: a scale of 1.0002 and a uniform skew, ``e2 = -5.2e-4``
    on every WF chip, see :func:`corrected_position`.

    Returns
    -------
    (2, 2) ndarray, output units per raw pixel.
    """
    poly = distortion_polynomial(chip, solution, wavelength_nm)
    return poly.jacobian(np.array([CHIP_CENTER[0]]), np.array([CHIP_CENTER[1]]))[0]


def _as_xy(x, y):
    x, y = arguments.pixels(x, "x"), arguments.pixels(y, "y")
    arguments.matching_lengths(x=x, y=y)  # a scalar applies to all; unequal arrays are an error
    return np.broadcast_arrays(np.atleast_1d(x), np.atleast_1d(y))


def _per_chip(chip, x, y, func, tail):
    """Apply ``func(chip, x, y)`` -> array of shape ``x.shape + tail`` where
    ``chip`` may be a scalar or an array broadcasting with ``x``; one call per
    distinct chip (at most four), never per object."""
    _check_chip(chip)
    chip = np.asarray(chip)
    if chip.ndim == 0:
        return func(int(chip), x, y)
    chip = np.broadcast_to(chip, x.shape)
    out = np.full(x.shape + tail, np.nan)
    for c in np.unique(chip):
        sel = chip == c
        out[sel] = func(int(c), x[sel], y[sel])
    return out


def _corrected(chip, x, y, solution, wavelength_nm, linear):
    poly, p0, Linv = _frame(chip, solution, float(wavelength_nm), linear)
    offset = poly.value(x, y) - p0
    return np.asarray(CHIP_CENTER) + offset @ Linv.T


def _normalised_jacobian(chip, x, y, solution, wavelength_nm, linear):
    """``M = dx/dx' = L^-1 J(x')``, the Jacobian of :func:`corrected_position`."""
    poly, _, Linv = _frame(chip, solution, float(wavelength_nm), linear)
    return np.matmul(Linv, poly.jacobian(x, y))


def position_jacobian(chip, x_obs, y_obs, solution=DEFAULT_SOLUTION,
                      wavelength_nm=DEFAULT_WAVELENGTH_NM, linear="full"):
    """Jacobian ``M = dx/dx'`` of :func:`corrected_position` (analytic).

    ``M = L^{-1} J(x')``, identity at the chip centre.  A simulator that
    renders a true-frame image onto raw pixels can use ``M^{-1}`` as the local
    linear map true -> observed (``x' - x'_0 = M^{-1} (x - x_0)``).

    Parameters
    ----------
    chip, x_obs, y_obs, solution, wavelength_nm, linear
        As :func:`corrected_position`.

    Returns
    -------
    ndarray, shape ``x.shape + (2, 2)``
        ``M[..., i, j] = dx_i / dx'_j``, dimensionless.
    """
    _check_solution(solution)
    x, y = _as_xy(x_obs, y_obs)
    return _per_chip(chip, x, y, lambda c, xx, yy: _normalised_jacobian(
        c, xx, yy, solution, wavelength_nm, linear), (2, 2))


def corrected_position(chip, x_obs, y_obs, solution=DEFAULT_SOLUTION,
                       wavelength_nm=DEFAULT_WAVELENGTH_NM, linear="full"):
    """True (distortion-corrected) chip position of an observed position.

    .. math::
        \\mathbf{x} = \\mathbf{c} + L^{-1}\\,[P(\\mathbf{x}') - P(\\mathbf{c})],
        \\qquad L = \\left.\\frac{\\partial P}{\\partial \\mathbf{x}'}\\right|_{\\mathbf{c}}

    with ``P`` the published polynomial (:func:`distortion_polynomial`) and
    ``c`` the chip centre (399.5, 399.5).  By construction ``x = x'`` and
    ``dx/dx' = I`` at the centre: only the non-linear (shape) distortion is
    left, in chip pixels.

    Why the linear part goes: a uniform scale and rotation is a change of
    frame, absorbed by the plate scale and chip orientation (the "cubic"
    solution's linear part is a 90 deg rotation and a x2.187 scale into the
    PC metachip; the Trauger one is a 1.0002 scale), and it changes no shape.
    The solutions also carry a small uniform skew, on which they disagree:
    as the ellipticity it would give a round source on a WF chip, Trauger
    ``|e| = 5.2e-4`` (the same on all three), Anderson & King and IDCTAB
    0.8-3.3e-4 (smallest on WF3, their reference chip), the Handbook cubic
    ~1e-3 (its metachip frame).  It follows each solution's choice of
    frame rather than the optics, and is at or below the paper's
    ``|<e>| < 0.001``.  (On PC1 the three solutions agree on
    ``e2 ~ -1.3e-3 ... -1.7e-3``.)  ``linear="full"`` removes it;
    ``linear="similarity"`` removes only scale and rotation and keeps it.

    Parameters
    ----------
    chip : int or array_like of int
        1 (PC1) to 4 (WF4); scalar or one per position.
    x_obs, y_obs : array_like
        Observed (raw) chip position, 0-based pixels, (x, y) order.
    solution : str
        ``"trauger"`` (default), ``"cubic"``, ``"anderson_king"``, ``"idctab"``.
    wavelength_nm : float
        Effective wavelength for ``"trauger"``, nm (default 800, F814W).
    linear : {"full", "similarity"}
        Which part of the centre Jacobian to remove.

    Returns
    -------
    x_true, y_true : ndarray
        Corrected position, 0-based chip pixels; NaN where the input is not
        finite.
    """
    _check_solution(solution)
    x, y = _as_xy(x_obs, y_obs)
    out = _per_chip(chip, x, y,
                    lambda c, xx, yy: _corrected(c, xx, yy, solution, wavelength_nm, linear), (2,))
    return out[..., 0], out[..., 1]


def observed_position(chip, x_true, y_true, solution=DEFAULT_SOLUTION,
                      wavelength_nm=DEFAULT_WAVELENGTH_NM, linear="full",
                      tol=1e-9, max_iter=20):
    """Observed (raw) chip position of a true position: the inverse of
    :func:`corrected_position`, by vectorised Newton iterations.

    Solves ``corrected_position(x') = x`` with
    ``x'_{k+1} = x'_k - M(x'_k)^{-1} [corrected_position(x'_k) - x]``,
    ``M = dx/dx'`` from the analytic derivatives, starting at ``x' = x``.
    The distortion is a few pixels, so 3-4 steps reach ``tol``.

    Parameters
    ----------
    chip, solution, wavelength_nm, linear
        As :func:`corrected_position`.
    x_true, y_true : array_like
        True (corrected) position, 0-based chip pixels.
    tol : float
        Stop when every step is below this, pixels.
    max_iter : int
        Iteration cap; positions far off the chip may not converge and keep
        the last iterate.

    Returns
    -------
    x_obs, y_obs : ndarray
        0-based raw chip pixels; NaN where the input is not finite.
    """
    _check_solution(solution)
    xt, yt = _as_xy(x_true, y_true)
    target = np.stack([xt, yt], -1)

    def solve(c, xx, yy):
        goal = np.stack([xx, yy], -1)
        guess = goal.copy()
        for _ in range(max_iter):
            resid = _corrected(c, guess[..., 0], guess[..., 1], solution, wavelength_nm, linear) - goal
            M = _normalised_jacobian(c, guess[..., 0], guess[..., 1], solution, wavelength_nm, linear)
            step = np.linalg.solve(M, resid[..., None])[..., 0]
            guess = guess - step
            if not np.any(np.abs(step) > tol):  # NaN steps (non-finite input) end the loop too
                break
        return guess

    out = _per_chip(chip, target[..., 0], target[..., 1], solve, (2,))
    return out[..., 0], out[..., 1]


def distortion_matrix(chip, x, y, solution=DEFAULT_SOLUTION,
                      wavelength_nm=DEFAULT_WAVELENGTH_NM, linear="full", exact=False):
    """Camera distortion matrix ``phi_ij`` (eq:phi_def) at chip positions.

    With ``x' = x + dx(x)`` (eq:deltax; observed ``x'``, true ``x``) the
    polynomials give ``x(x')``, so

    .. math::
        \\phi_{ij} = \\frac{\\partial\\,\\delta x_i}{\\partial x_j}
                  = \\delta_{ij} - M_{ij} + O(\\phi^2), \\qquad
        M = \\frac{\\partial \\mathbf{x}}{\\partial \\mathbf{x}'} = L^{-1} J(\\mathbf{x}'),

    with ``J`` the analytic Jacobian of the published polynomial and ``L`` its
    value at the chip centre (see :func:`corrected_position` for why ``L`` is
    removed).  ``phi = [[kappa + g1, g2 + rho], [g2 - rho, kappa - g1]]``;
    it vanishes at the chip centre.  ``exact=True`` returns
    ``M^{-1} - I`` instead (the two differ by ``O(phi^2)`` ~ 1e-4).

    Parameters
    ----------
    chip : int or array_like of int
        1 (PC1) to 4 (WF4); scalar or one per position.
    x, y : array_like
        Observed chip positions (0-based pixels, (x, y) order), where the
        moments are measured.  phi varies on scales of hundreds of pixels, so
        observed and true positions give the same phi to ~1e-5.
    solution : str
        ``"trauger"`` (default), ``"cubic"``, ``"anderson_king"``, ``"idctab"``.
    wavelength_nm : float
        Effective wavelength for ``"trauger"``, nm (default 800, F814W).
    linear : {"full", "similarity"}
        See :func:`corrected_position`.
    exact : bool
        Return ``M^-1 - I`` rather than the first-order ``I - M``.

    Returns
    -------
    phi : ndarray, shape ``x.shape + (2, 2)``
        Dimensionless; index 0 = x, 1 = y; NaN where the input is not finite.

    Examples
    --------
    >>> phi = distortion_matrix(2, [399.5, 0.0], [399.5, 0.0])
    >>> bool(abs(phi[0]).max() < 1e-12), phi.shape
    (True, (2, 2, 2))
    """
    _check_solution(solution)
    x, y = _as_xy(x, y)

    def phi(c, xx, yy):
        M = _normalised_jacobian(c, xx, yy, solution, wavelength_nm, linear)
        if exact:
            return np.linalg.inv(M) - np.eye(2)
        return np.eye(2) - M

    return _per_chip(chip, x, y, phi, (2, 2))


def distortion_ellipticity(chip, x, y, **kwargs):
    """Ellipticity a round source gets from the camera distortion (eq:epsilon_phi).

    .. math::
        \\epsilon^\\phi_i = 2\\gamma_i, \\quad
        \\gamma_1 = (\\phi_{11} - \\phi_{22})/2, \\quad
        \\gamma_2 = (\\phi_{12} + \\phi_{21})/2

    (eq:phi_def), to first order; for unweighted moments of a circular source.

    Parameters
    ----------
    chip, x, y, **kwargs
        As :func:`distortion_matrix`.

    Returns
    -------
    e1, e2 : ndarray
        Dimensionless, in the chip frame (:mod:`ksbcore.conventions`).
    """
    phi = distortion_matrix(chip, x, y, **kwargs)
    return phi[..., 0, 0] - phi[..., 1, 1], phi[..., 0, 1] + phi[..., 1, 0]


def radial_test(chip, x, y, center=CHIP_CENTER, **kwargs):
    """The paper's radial-or-tangential test of the displacement (eq:ephi_radial).

    For a radial displacement ``dx = f(r) x/r`` the distortion ellipticity is
    ``(df/dr - f/r) e^x`` with ``e^x`` the unit radial ellipticity field, so
    ``df/dr - f/r > 0`` means a radial pattern, ``< 0`` tangential.  Here
    ``f = dx . r_hat`` is the radial part of the actual displacement
    ``dx = x' - x`` (observed minus true), and ``df/dr = r_hat . phi . r_hat``
    its derivative along the radius (analytic).

    Parameters
    ----------
    chip, x, y, **kwargs
        As :func:`distortion_matrix`; ``x, y`` observed positions.
    center : (float, float)
        Centre of the radial field, pixels (default the chip centre).

    Returns
    -------
    dict of ndarray
        ``f`` (pixels), ``dfdr`` (dimensionless), ``f_over_r``
        (dimensionless) and ``radial = dfdr - f_over_r`` (positive: radial).
        NaN at the centre itself.
    """
    x, y = _as_xy(x, y)
    xt, yt = corrected_position(chip, x, y, **kwargs)
    phi = distortion_matrix(chip, x, y, **kwargs)
    rx, ry = x - center[0], y - center[1]
    r = np.hypot(rx, ry)
    with np.errstate(invalid="ignore", divide="ignore"):
        ux, uy = rx / r, ry / r
        f = (x - xt) * ux + (y - yt) * uy
        dfdr = (ux * (phi[..., 0, 0] * ux + phi[..., 0, 1] * uy)
                + uy * (phi[..., 1, 0] * ux + phi[..., 1, 1] * uy))
        f_over_r = f / r
    return {"f": f, "dfdr": dfdr, "f_over_r": f_over_r, "radial": dfdr - f_over_r}

