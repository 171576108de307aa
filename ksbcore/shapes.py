"""Shapes from moments: size, ellipticity, axes, spinors and rotations.

All functions take batched tensors (see :mod:`ksbcore.tensors`), shapes
``(N, 2, 2)`` and ``(N, 2, 2, 2, 2)``, and return new arrays.  Conventions
(pixel order, e, rotation sense) are in :mod:`ksbcore.conventions`.
"""

import numpy as np

from . import arguments
from .wfpc2_geometry import CHIP_CENTER


def d2(J):
    """Mean square radius ``d^2 = (J11 + J22)/2`` (eq:d_def), pixels^2."""
    J = np.asarray(J, dtype=float)
    return 0.5 * (J[..., 0, 0] + J[..., 1, 1])


def ellipticity(J):
    """Ellipticity ``(e1, e2) = (J11 - J22, 2 J12)/(J11 + J22)`` (eq:epsilon_def).

    NaN where the trace is not positive.
    """
    J = np.asarray(J, dtype=float)
    trace = J[..., 0, 0] + J[..., 1, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        good = trace > 0
        e1 = np.where(good, (J[..., 0, 0] - J[..., 1, 1]) / trace, np.nan)
        e2 = np.where(good, 2.0 * J[..., 0, 1] / trace, np.nan)
    return e1, e2


def axes(J):
    """Weighted major and minor radii and position angle.

    Returns
    -------
    a, b : ndarray
        ``(a^2, b^2) = [J11 + J22 +- sqrt((J11 - J22)^2 + 4 J12^2)] / 2``,
        pixels; NaN where ``b^2 < 0`` (not positive definite).
    alpha : ndarray
        Position angle of the major axis, radians counter-clockwise from +x,
        in ``(-pi/2, pi/2]``, from ``tan 2 alpha = 2 J12 / (J11 - J22)``.
    """
    J = np.asarray(J, dtype=float)
    j11, j12, j22 = J[..., 0, 0], J[..., 0, 1], J[..., 1, 1]
    root = np.sqrt((j11 - j22) ** 2 + 4 * j12**2)
    with np.errstate(invalid="ignore"):
        a = np.sqrt(0.5 * (j11 + j22 + root))
        b2 = 0.5 * (j11 + j22 - root)
        b = np.where(b2 >= 0, np.sqrt(np.abs(b2)), np.nan)
    alpha = 0.5 * np.arctan2(2 * j12, j11 - j22)
    return a, b, alpha


def is_positive_definite(J):
    """True where the symmetric 2x2 tensor is finite and positive definite."""
    J = np.asarray(J, dtype=float)
    det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
    with np.errstate(invalid="ignore"):
        return np.isfinite(det) & (J[..., 0, 0] > 0) & (det > 0)


def spinors(J, J4, omega):
    """The spinors of the 4th-order moments (section "rotations").

    Parameters
    ----------
    J : (N, 2, 2) array
        Quadrupole moments, pixels^2 (for ``d^2``).
    J4 : (N, 2, 2, 2, 2) array
        Fourth-order moments, pixels^4.
    omega : float or (N,) array
        Weight width the moments correspond to (``omega_g`` after the isotropic
        correction), pixels.

    Returns
    -------
    dict with ``lam`` (scalar), ``mu1, mu2`` (spin 2), ``nu1, nu2`` (spin 4),
    each normalised by ``2 d^2 omega^2``:

    .. math::
        \\lambda = (J_{1111} + 2 J_{1122} + J_{2222}) / (2 d^2 \\omega^2),\\;
        \\mu = (-J_{1111} + J_{2222},\\; -2 (J_{1112} + J_{1222})) / (2 d^2 \\omega^2),\\;
        \\nu = (J_{1111} - 6 J_{1122} + J_{2222},\\; 4 (J_{1112} - J_{1222})) / (2 d^2 \\omega^2)
    """
    J4 = np.asarray(J4, dtype=float)
    norm = 2.0 * d2(J) * np.asarray(omega, dtype=float) ** 2
    q1111, q1112, q1122 = J4[..., 0, 0, 0, 0], J4[..., 0, 0, 0, 1], J4[..., 0, 0, 1, 1]
    q1222, q2222 = J4[..., 0, 1, 1, 1], J4[..., 1, 1, 1, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        return {
            "lam": (q1111 + 2 * q1122 + q2222) / norm,
            "mu1": (-q1111 + q2222) / norm,
            "mu2": -2 * (q1112 + q1222) / norm,
            "nu1": (q1111 - 6 * q1122 + q2222) / norm,
            "nu2": 4 * (q1112 - q1222) / norm,
        }


def rotation_matrix(phi):
    """``R(phi) = [[cos, -sin], [sin, cos]]`` (eq:r_matrix), batched over phi."""
    phi = np.asarray(phi, dtype=float)
    c, s = np.cos(phi), np.sin(phi)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def rotate_tensor(T, phi, rank):
    """Components of a rank-``rank`` tensor in a frame rotated by ``phi``.

    ``T'_{ij..} = R_ia(-phi) R_jb(-phi) ... T_{ab..}`` (section "rotations"),
    over the last ``rank`` axes of ``T``; ``phi`` (radians, counter-clockwise)
    is a scalar or broadcasts against the batch axes.
    """
    T = np.asarray(T, dtype=float)
    R = rotation_matrix(-np.asarray(phi, dtype=float))
    letters = "abcdefgh"[:rank]
    out = T
    for k in range(rank):
        spec = f"...z{letters[k]},...{letters}->...{letters[:k]}z{letters[k + 1:]}"
        out = np.einsum(spec, R, out)
    return out


def rotate_spinor(v1, v2, spin, phi):
    """Components ``v' = R(-spin * phi) v`` of an ``spin``-spinor in a frame
    rotated counter-clockwise by ``phi`` (section "rotations")."""
    c, s = np.cos(spin * np.asarray(phi)), np.sin(spin * np.asarray(phi))
    return c * v1 + s * v2, -s * v1 + c * v2


def polar_angle(x, y, center=CHIP_CENTER):
    """Polar angle about ``center`` (pixels, (x, y) order), radians
    counter-clockwise from +x."""
    return np.arctan2(np.asarray(y, float) - center[1], np.asarray(x, float) - center[0])


def rotate_ellipticity(e1, e2, x, y, center=CHIP_CENTER):
    """Rotated ellipticity about a chip centre (section "Application to HST").

    ``e^r_i = R_ij(-2 phi) e_j``:
    ``e1r = e1 cos 2phi + e2 sin 2phi``, ``e2r = -e1 sin 2phi + e2 cos 2phi``,
    with ``phi`` the polar angle of ``(x, y)`` about ``center``,
    counter-clockwise from +x.  ``e1r > 0`` radial, ``< 0`` tangential;
    ``e2r > 0`` anti-clockwise swirl.

    Parameters
    ----------
    e1, e2 : array_like
        Ellipticity in the chip frame (eq:epsilon_def).
    x, y : array_like
        Positions, 0-based pixels in (x, y) order.
    center : (float, float)
        Chip centre, default (399.5, 399.5) for an 800 x 800 chip.

    Returns
    -------
    e1r, e2r : ndarray

    Examples
    --------
    A radial stretch to the right of the centre is ``e1r = +1``:

    >>> e1r, e2r = rotate_ellipticity(0.0, 1.0, 399.5 + 10, 399.5 + 10)
    >>> print(round(float(e1r), 12), round(float(e2r), 12))
    1.0 0.0
    """
    e1, e2 = arguments.numbers(e1, "e1", unit=None), arguments.numbers(e2, "e2", unit=None)
    x, y = arguments.pixels(x, "x"), arguments.pixels(y, "y")
    arguments.matching_lengths(e1=e1, e2=e2, x=x, y=y)
    return rotate_spinor(e1, e2, 2, polar_angle(x, y, center))


def ellipticity_from_rotated(e1r, e2r, phi):
    """Chip-frame ellipticity of an object with rotated ellipticity ``(e1r, e2r)``
    at polar angle ``phi`` about the chip centre: the inverse of
    :func:`rotate_ellipticity`, ``e_i = R_ij(2 phi) e^r_j``
    (:mod:`ksbcore.conventions`, "Rotated ellipticity").

    Parameters
    ----------
    e1r, e2r : array_like
        Rotated ellipticity (``e1r > 0`` radial, ``e2r > 0`` anti-clockwise swirl).
    phi : array_like
        Polar angle of the object about the chip centre, radians counter-clockwise from +x.

    Returns
    -------
    e1, e2 : ndarray

    Examples
    --------
    A radial ellipse straight above the centre (phi = 90 deg) is stretched along y, ``e1 < 0``:

    >>> e1, e2 = ellipticity_from_rotated(0.4, 0.0, np.pi / 2)
    >>> print(round(float(e1), 12), round(float(e2), 12) + 0.0)
    -0.4 0.0
    """
    return rotate_spinor(np.asarray(e1r, float), np.asarray(e2r, float), 2, -np.asarray(phi, float))


def axis_ratio(e1, e2):
    """Axis ratio and major-axis angle of the ellipse of ellipticity ``(e1, e2)``.

    From ``|e| = (a^2 - b^2) / (a^2 + b^2)`` (eq:epsilon_def for an ellipse
    of radii ``a >= b``): ``b / a = sqrt((1 - |e|) / (1 + |e|))``; the major
    axis lies at ``atan2(e2, e1) / 2``.

    Parameters
    ----------
    e1, e2 : array_like
        Ellipticity, ``|e| <= 1``.

    Returns
    -------
    q : ndarray
        ``b / a`` in ``[0, 1]``; NaN where ``|e| > 1``.
    alpha : ndarray
        Position angle of the major axis, radians counter-clockwise from +x.
    """
    e1, e2 = np.asarray(e1, float), np.asarray(e2, float)
    modulus = np.hypot(e1, e2)
    with np.errstate(invalid="ignore"):
        q = np.where(modulus <= 1, np.sqrt(np.clip((1 - modulus) / (1 + modulus), 0, 1)), np.nan)
    return q, 0.5 * np.arctan2(e2, e1)


def shape_columns(J, J4, omega):
    """The derived shape columns of a moments table: ``d2, e1, e2, lam, mu1,
    mu2, nu1, nu2`` from ``J``, ``J4`` and their weight width ``omega``."""
    e1, e2 = ellipticity(J)
    return {"d2": d2(J), "e1": e1, "e2": e2, **spinors(J, J4, omega)}


def component_shape_columns(j2, j4, omega):
    """:func:`shape_columns` from ``(3, N)`` and ``(5, N)`` components
    (:mod:`ksbcore.tensors`), with no tensor built: ``d2, e1, e2`` (eq:d_def,
    eq:epsilon_def) and the spinors of :func:`spinors`."""
    j11, j12, j22 = j2
    q1111, q1112, q1122, q1222, q2222 = j4
    trace = j11 + j22
    with np.errstate(invalid="ignore", divide="ignore"):
        good = trace > 0
        e1 = np.where(good, (j11 - j22) / trace, np.nan)
        e2 = np.where(good, 2.0 * j12 / trace, np.nan)
        norm = trace * np.asarray(omega, dtype=float) ** 2  # 2 d^2 omega^2
        return {
            "d2": 0.5 * trace, "e1": e1, "e2": e2,
            "lam": (q1111 + 2 * q1122 + q2222) / norm,
            "mu1": (-q1111 + q2222) / norm,
            "mu2": -2 * (q1112 + q1222) / norm,
            "nu1": (q1111 - 6 * q1122 + q2222) / norm,
            "nu2": 4 * (q1112 - q1222) / norm,
        }
