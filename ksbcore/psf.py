"""Unweighted PSF moments from weighted star moments (paper section "Measurement of the PSF with Stars").

Stars are measured with a Gaussian weight of width ``omega_*`` (pixels); the
corrections need the *unweighted* PSF moments ``P_ij`` and ``P_ijkl``
(eq:pij_def, eq:pijkl_def).  Two inversions are offered:

``method="paper"``
    The series of eq:pij_correction and eq:pijkl_correction,
    ``P_ij = J*_ij - [J*_ij J*_kk - J*_ijkk] / (2 omega*^2)``,
    ``P_ijkl = J*_ijkl``.  For a Gaussian PSF of radius ``g = 0.89`` px at
    ``omega* = 2`` px it returns a ``g^2`` 2.7% too small (the series is
    truncated at ``O(g^6/omega*^4)``).

``method="improved"`` (default)
    Exact for a Gaussian PSF.  A Gaussian of covariance ``P`` weighted by a
    circular Gaussian of width ``omega`` is a Gaussian of covariance
    ``S = (P^-1 + omega^-2 I)^-1``, so

    .. math:: P = (J^{*-1} - \\omega_*^{-2} I)^{-1}.

    For the fourth order write the star moments as their Gaussian part plus
    the excess kurtosis ``K*_ijkl = J*_ijkl - 3 J*_(ij J*_kl)`` (the sum of the
    3 pairings).  Multiplying a density by the Gaussian weight changes only the
    quadratic part of its logarithm, so in an Edgeworth expansion about the
    Gaussian of covariance ``P`` the quartic Hermite term keeps its coefficient
    ``k_abcd P^-1_ai P^-1_bj P^-1_ck P^-1_dl x_i x_j x_k x_l``; re-expressed
    about ``S`` this is a fourth cumulant ``k' = M^(x4) k`` with
    ``M = S P^-1``.  Inverting, with ``N = P J*^-1 = (I - J*/omega*^2)^-1``:

    .. math::
        P_{ijkl} = 3 P_{(ij} P_{kl)} + N_{ia} N_{jb} N_{kc} N_{ld} K^*_{abcd}.

    This is exact for a Gaussian PSF (``K* = 0``), first-order exact in the
    PSF's kurtosis, and reduces to eq:pijkl_correction as ``omega* -> inf``
    (``N -> I``, ``P -> J*``).  (The same expansion gives the kurtosis term of
    the quadrupole, ``J*_ij = S_ij - K*_ijkl N_kl / (2 omega*^2)``, which
    reproduces the ``P_ijkk`` term of eq:jij_star; it is applied with
    ``kurtosis=True``.  By default the quadrupole is the exact Gaussian
    inversion: for the HST PSF, whose moments diverge, the kurtosis term only
    makes ``P`` depend more on ``omega*``.)

The PSF moments are then corrected for the camera distortion with
eq:jij_dcorrection and eq:jijkl_dcorrection at ``omega -> inf``
(:func:`correct_psf_distortion`), and decomposed as eq:pij_decomp
(:func:`psf_size_ellipticity`).  Conventions: :mod:`ksbcore.conventions`.
"""

import numpy as np
from astropy.table import Table

from . import flags as fl
from .distortion import undistort_moments
from . import arguments
from .errors import DataError
from .shapes import is_positive_definite
from .tensors import QUAD_SUFFIXES, QUARTIC_SUFFIXES, quad_columns, quad_tensor, quartic_columns, quartic_tensor
from .vocabulary import MOMENT_METHODS

__all__ = ["psf_moments", "correct_psf_distortion", "psf_size_ellipticity", "invert_star_moments",
           "PSF_COLUMNS", "PASS_THROUGH"]

#: Moment columns of a PSF table (pixels^2 and pixels^4).
PSF_COLUMNS = tuple("p" + s for s in QUAD_SUFFIXES + QUARTIC_SUFFIXES)
#: Columns copied unchanged from the star table when present.
PASS_THROUGH = ("id", "x", "y", "chip", "mag", "flux")
_METHODS = MOMENT_METHODS


def psf_size_ellipticity(p11, p12, p22):
    """PSF radius and ellipticity from unweighted moments (eq:pij_decomp).

    .. math::
        P_{ij} = g^2 \\begin{pmatrix} 1 + e^p_1 & e^p_2 \\\\ e^p_2 & 1 - e^p_1 \\end{pmatrix},
        \\quad g^2 = (P_{11} + P_{22})/2,\\quad
        e^p = (P_{11} - P_{22},\\; 2 P_{12}) / (P_{11} + P_{22})

    Parameters
    ----------
    p11, p12, p22 : array_like
        Unweighted PSF moments, pixels^2.

    Returns
    -------
    g, e1, e2 : ndarray
        Radius (pixels) and ellipticity; NaN where ``g^2`` is not positive.

    Examples
    --------
    >>> g, e1, e2 = psf_size_ellipticity(0.88, 0.04, 0.72)
    >>> print(round(float(g), 6), round(float(e1), 6), round(float(e2), 6))
    0.894427 0.1 0.05
    """
    p11, p12, p22 = (np.asarray(v, dtype=float) for v in (p11, p12, p22))
    g2 = 0.5 * (p11 + p22)
    with np.errstate(invalid="ignore", divide="ignore"):
        good = g2 > 0
        g = np.where(good, np.sqrt(np.where(good, g2, 1.0)), np.nan)
        e1 = np.where(good, (p11 - p22) / (2 * g2), np.nan)
        e2 = np.where(good, p12 / g2, np.nan)
    return g, e1, e2


def _gauss_j4(S):
    """``3 S_(ij S_kl)``: the fourth moments of a Gaussian of covariance S."""
    return (np.einsum("...ij,...kl->...ijkl", S, S) + np.einsum("...ik,...jl->...ijkl", S, S)
            + np.einsum("...il,...jk->...ijkl", S, S))


def _safe_inv(M):
    """Batched 2x2 inverse; NaN (not an exception) where singular or non-finite."""
    det = M[..., 0, 0] * M[..., 1, 1] - M[..., 0, 1] * M[..., 1, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        adj = np.stack([np.stack([M[..., 1, 1], -M[..., 0, 1]], -1),
                        np.stack([-M[..., 1, 0], M[..., 0, 0]], -1)], -2)
        return adj / np.where(det != 0, det, np.nan)[..., None, None]


def invert_star_moments(Js, J4s, omega_star, *, method="improved", kurtosis=False):
    """Unweighted PSF moments from weighted star moments (arrays).

    Parameters
    ----------
    Js, J4s : (N, 2, 2) and (N, 2, 2, 2, 2) arrays
        Star moments weighted with width ``omega_star``, pixels^2 and pixels^4.
    omega_star : float or (N,) array
        Weight width of the star moments, pixels.
    method : {"improved", "paper"}
        See the module docstring: eq:pij_correction / eq:pijkl_correction, or
        the exact Gaussian inversion with its fourth-order counterpart.
    kurtosis : bool
        ``method="improved"`` only: add the first-order kurtosis term to the
        quadrupole (module docstring).

    Returns
    -------
    P, P4 : arrays, pixels^2 and pixels^4; NaN where the inversion fails
    (``J*`` not below ``omega*^2``: a star as wide as its weight).
    """
    Js = np.asarray(Js, dtype=float)
    J4s = np.asarray(J4s, dtype=float)
    inv_w2 = 1.0 / np.asarray(omega_star, dtype=float) ** 2
    inv_w2 = inv_w2.reshape(inv_w2.shape + (1, 1))
    eye = np.eye(2)
    if method == "paper":
        trace = (Js[..., 0, 0] + Js[..., 1, 1])[..., None, None]
        J4_kk = J4s[..., 0, 0] + J4s[..., 1, 1]  # J*_ijkk
        P = Js - 0.5 * inv_w2 * (Js * trace - J4_kk)
        return P, J4s.copy()
    if method != "improved":
        msg = f"method must be one of {_METHODS}, got {method!r}"
        raise DataError(msg)
    N = _safe_inv(eye - Js * inv_w2)  # P J*^-1
    K = J4s - _gauss_j4(Js)  # excess kurtosis of the weighted star
    S = Js
    if kurtosis:
        S = Js + 0.5 * inv_w2 * np.einsum("...ijkl,...kl->...ij", K, N)
    P = _safe_inv(_safe_inv(S) - inv_w2 * eye)
    P4 = _gauss_j4(P) + np.einsum("...ia,...jb,...kc,...ld,...abcd->...ijkl", N, N, N, N, K)
    return P, P4


def _psf_table(P, P4, flags, source):
    g, e1, e2 = psf_size_ellipticity(P[..., 0, 0], P[..., 0, 1], P[..., 1, 1])
    bad = ~is_positive_definite(P) | ~np.all(np.isfinite(P4), axis=(-4, -3, -2, -1))
    flags = np.asarray(flags, dtype=np.int64) | np.where(bad, fl.PSF_INVALID, 0)
    cols = {name: source[name] for name in PASS_THROUGH if name in source.colnames}
    moments = {**quad_columns(P, "p"), **quartic_columns(P4, "p")}
    for name, values in moments.items():
        cols[name] = np.where(bad, np.nan, values)
    cols.update(g=np.where(bad, np.nan, g), e1=np.where(bad, np.nan, e1), e2=np.where(bad, np.nan, e2))
    cols["flags"] = flags
    return Table(cols)


def _require(table, names, what):
    missing = [name for name in names if name not in table.colnames]
    if missing:
        msg = f"{what} table lacks column(s) {', '.join(missing)}"
        raise DataError(msg)


def psf_moments(stars, omega_star=None, *, method="improved", kurtosis=False):
    """Unweighted PSF moments from measured star moments.

    eq:pij_correction and eq:pijkl_correction (``method="paper"``) or the
    exact Gaussian inversion and its fourth-order counterpart
    (``method="improved"``, default); see the module docstring for both.

    Parameters
    ----------
    stars : astropy.table.Table
        A ``measure_moments`` table: ``j11 ... j2222`` (pixels^2, pixels^4),
        ``flags`` and, unless ``omega_star`` is given, ``omega``.
    omega_star : float, (N,) array or None
        Weight width of the star moments, pixels; default the ``omega``
        column.
    method : {"improved", "paper"}
    kurtosis : bool
        ``method="improved"`` only: include the first-order kurtosis term in
        the quadrupole inversion (off by default).

    Returns
    -------
    astropy.table.Table
        One row per star, in input order: ``p11, p12, p22`` (pixels^2),
        ``p1111 ... p2222`` (pixels^4), ``g`` (pixels), ``e1, e2``
        (eq:pij_decomp), ``omega_star`` (pixels), ``flags``, plus ``id, x, y,
        chip, mag, flux`` when present.  ``flags`` is the star's flags, plus
        ``PSF_INVALID`` where the star's moments are unusable
        (:data:`ksbcore.flags.BAD_MOMENTS`) or the inversion fails (NaN there).

    Examples
    --------
    A round Gaussian star of radius 0.89 px measured at omega* = 2 px has
    ``J* = (0.89^-2 + 2^-2)^-1``; the improved inversion returns g = 0.89:

    >>> from astropy.table import Table
    >>> s2 = 1 / (1 / 0.89**2 + 1 / 4)
    >>> star = Table({"j11": [s2], "j12": [0.0], "j22": [s2], "j1111": [3 * s2**2],
    ...               "j1112": [0.0], "j1122": [s2**2], "j1222": [0.0], "j2222": [3 * s2**2],
    ...               "flags": [0]})
    >>> print(round(float(psf_moments(star, 2.0)["g"][0]), 10))
    0.89
    >>> print(round(float(psf_moments(star, 2.0, method="paper")["g"][0]), 4))
    0.8778
    """
    stars = arguments.table(stars, "stars")
    _require(stars, ["j" + s for s in QUAD_SUFFIXES + QUARTIC_SUFFIXES] + ["flags"], "star")
    if omega_star is None:
        _require(stars, ["omega"], "star")
        omega_star = np.asarray(stars["omega"], dtype=float)
    omega_star = arguments.pixels(omega_star, "omega_star")
    if omega_star.ndim == 1 and omega_star.size != len(stars):
        msg = f"omega_star: has {omega_star.size} values for {len(stars)} stars (one, or one per star)"
        raise DataError(msg)
    omega_star = np.broadcast_to(omega_star, (len(stars),))
    if not np.all((omega_star > 0) & np.isfinite(omega_star)):
        msg = "omega_star must be positive and finite (pixels)"
        raise DataError(msg)
    in_flags = np.asarray(stars["flags"], dtype=np.int64)
    P, P4 = invert_star_moments(quad_tensor(stars), quartic_tensor(stars), omega_star, method=method,
                                kurtosis=kurtosis)
    bad_in = (in_flags & fl.BAD_MOMENTS) != 0
    flags = in_flags | np.where(bad_in, fl.PSF_INVALID, 0)
    P[bad_in] = np.nan
    P4[bad_in] = np.nan
    out = _psf_table(P, P4, flags, stars)
    out["omega_star"] = omega_star.copy()
    return out


def correct_psf_distortion(psf, phi):
    """Correct PSF moments for the camera distortion.

    eq:jij_dcorrection and eq:jijkl_dcorrection with ``omega -> inf``:
    ``P_ij = P'_ij - P'_ik phi_jk - P'_jk phi_ik`` and
    ``P_ijkl = P'_ijkl - 4 P'_m[ijk phi_l]m``, to first order in ``phi``.

    Parameters
    ----------
    psf : astropy.table.Table
        A :func:`psf_moments` table (``p11 ... p2222``, ``flags``).
    phi : (N, 2, 2) or (2, 2) array
        Camera distortion matrix (eq:phi_def) at each star, e.g. from
        ``ksbcore.wfpc2.distortion_matrix``.

    Returns
    -------
    astropy.table.Table
        A copy with corrected ``p`` columns and recomputed ``g, e1, e2``;
        ``PSF_INVALID`` where the result is not positive definite.
    """
    _require(psf, list(PSF_COLUMNS) + ["flags"], "PSF")
    phi = np.asarray(phi, dtype=float)
    if phi.shape not in ((2, 2), (len(psf), 2, 2)):
        msg = f"phi must have shape (2, 2) or ({len(psf)}, 2, 2), got {phi.shape}"
        raise DataError(msg)
    P, P4 = undistort_moments(quad_tensor(psf, "p"), quartic_tensor(psf, "p"), phi, np.inf)
    out = _psf_table(P, P4, psf["flags"], psf)
    for name in psf.colnames:
        if name not in out.colnames:
            out[name] = psf[name]
    return out[[*psf.colnames, *(c for c in out.colnames if c not in psf.colnames)]]
