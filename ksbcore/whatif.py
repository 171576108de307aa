"""A single Gaussian galaxy through the whole chain, for teaching ("what if").

The dashboard's teaching view lets a user choose a galaxy, a PSF and a shear
and see what each correction stage measures.  Everything is Gaussian, so the
truth is known in closed form: a galaxy of intrinsic covariance ``C`` is lensed
(``L C L^T``, ``L = [[1 + g1, g2], [g2, 1 - g1]]``), convolved with a Gaussian
PSF of covariance ``P`` (covariances add) and distorted by the camera
(``A (.) A^T``, ``A = I + phi``, eq:phi_def), then sampled at pixel centres.
The star is the PSF alone, through the same camera.

The image is then measured and corrected with the library itself
(:func:`ksbcore.moments.measure_moments`, :func:`ksbcore.psf.psf_moments`,
:func:`ksbcore.psf.correct_psf_distortion`,
:func:`ksbcore.correct.correct_stages`), and compared at each stage with

- ``ideal``: the exact weighted ellipticity of the Gaussian that the stage is
  meant to leave (after ``d``: no camera; after ``a``: an isotropic PSF
  ``g^2 I``; after ``i``: no PSF, weighted with ``omega_g`` of eq:omega_g).
  A Gaussian of covariance ``S`` under a circular Gaussian weight of width
  ``omega`` (eq:w_Gaussian) has weighted moments of covariance
  ``(S^-1 + omega^-2 I)^-1``; for the last stage this is the paper's
  ``e_true = e [1 + (d / omega_g)^2 (1 - e^2)]^-1`` (section "validity").
- ``comb``: the paper's simplified model eq:comb (unweighted, first order in
  the distortion and the PSF anisotropy), with the galaxy's own unweighted
  lensed ellipticity ``e_L`` in the place of ``2 gamma``.

and the final shear estimate ``gamma = <e> / G`` (eq:gamma_epsilon, ``G`` of
eq:epsilon_gamma, :func:`ksbcore.shear.shear`) of the galaxy and its turned
copies (a ring) against the input shear, with whether the moment corrections
hold for it (flag ``MOMENT_BREAKDOWN``, :mod:`ksbcore.resolution`).

Conventions: :mod:`ksbcore.conventions`.
"""

import numpy as np
from astropy.table import Table

from . import flags as F
from .correct import correct_stages
from .diagnostics import comb_model
from .moments import measure_moments
from .psf import correct_psf_distortion, psf_moments
from .resolution import breakdown_explanation, table_breakdown
from .shapes import component_shape_columns
from .shear import shear
from .vocabulary import Stage

__all__ = ["what_if", "weighted_ellipticity", "RING"]
FLUX = 1.0e4  # counts of the rendered galaxy and star (noiseless)
#: Orientations of the galaxy measured together (k 180 / RING degrees) for the shear estimate.
RING = 4


def _ellipticity(S):
    trace = S[0, 0] + S[1, 1]
    return (S[0, 0] - S[1, 1]) / trace, 2 * S[0, 1] / trace


def weighted_ellipticity(S, omega):
    """Ellipticity of a Gaussian of covariance ``S`` (pixels^2) measured with a
    circular Gaussian weight of width ``omega`` (pixels; ``inf`` for unweighted).

    The weighted moments are those of covariance ``(S^-1 + omega^-2 I)^-1``
    (product of Gaussians, eq:w_Gaussian); e by eq:epsilon_def.

    >>> e1, e2 = weighted_ellipticity(np.diag([3.0, 1.0]), np.inf)
    >>> print(round(float(e1), 12), float(e2))
    0.5 0.0
    """
    S = np.asarray(S, float)
    if np.isfinite(omega):
        S = np.linalg.inv(np.linalg.inv(S) + np.eye(2) / float(omega) ** 2)
    return _ellipticity(S)


def _covariance(size, e1, e2):
    """``size^2 [[1 + e1, e2], [e2, 1 - e1]]`` (eq:d_def, eq:epsilon_def)."""
    return float(size) ** 2 * np.array([[1 + e1, e2], [e2, 1 - e1]], float)


def _render(S, half):
    c = np.arange(-half, half + 1, dtype=float)
    x, y = np.meshgrid(c, c)
    inv = np.linalg.inv(S)
    quad = inv[0, 0] * x**2 + 2 * inv[0, 1] * x * y + inv[1, 1] * y**2
    return FLUX * np.exp(-0.5 * quad) / (2 * np.pi * np.sqrt(np.linalg.det(S)))


def _rotate_spinor(e, angle):
    """A spin-2 quantity ``(e1, e2)`` turned by the position angle ``angle`` (radians)."""
    c, s = np.cos(2 * angle), np.sin(2 * angle)
    return np.array([c * e[0] - s * e[1], s * e[0] + c * e[1]])


def _render_row(covariances, half):
    """Gaussians of the given covariances side by side, one ``(2 half + 1)``-px
    stamp each (``12 sigma`` apart: no light crosses between them)."""
    return np.hstack([_render(C, half) for C in covariances])


def _exact_spinors(C_lensed, omega_g):
    """``e, lambda, mu`` of the exact ``omega_g``-weighted moments of Gaussians of
    covariance ``C_lensed`` (closed form: the weighted Gaussian has covariance
    ``S = (C^-1 + omega_g^-2 I)^-1`` and fourth moments ``3 S_(ij S_kl)``)."""
    S = np.linalg.inv(np.linalg.inv(C_lensed) + np.eye(2) / omega_g[:, None, None] ** 2)
    s11, s12, s22 = S[:, 0, 0], S[:, 0, 1], S[:, 1, 1]
    j4 = (3 * s11**2, 3 * s11 * s12, s11 * s22 + 2 * s12**2, 3 * s12 * s22, 3 * s22**2)
    return component_shape_columns((s11, s12, s22), j4, omega_g)


def _shear_rows(corrected, exact, gamma):
    """The shear estimates of :func:`what_if` (eq:epsilon_gamma, eq:gamma_epsilon)."""
    estimates = (("this galaxy", shear(corrected[:1])),
                 (f"ring of {RING}", shear(corrected)),
                 (f"ring of {RING}, exact moments", shear(exact)))
    rows = []
    for name, est in estimates:
        g1, g2 = est["gamma1"], est["gamma2"]
        rows.append((name, est["G"], g1, g2, gamma[0], gamma[1], g1 - gamma[0], g2 - gamma[1]))
    return Table(rows=rows, names=("estimate", "G", "gamma1", "gamma2", "gamma1_input", "gamma2_input",
                                   "gamma1_error", "gamma2_error"))


def what_if(d, e_gal=(0.0, 0.0), g=0.9, e_psf=(0.05, 0.0), gamma=(0.05, 0.0), *, phi=None,
            omega_star=2.0, omega_min=2.0, method="improved"):
    """Render, measure and correct one Gaussian galaxy; compare with closed forms.

    The galaxy is measured with the ``RING - 1`` copies of itself turned by
    ``k 180 / RING`` degrees (a ring: their intrinsic ellipticities average
    to zero), all in one image and one batched measurement, so that the shear
    can be estimated as the paper does, ``gamma = <e> / G`` (eq:gamma_epsilon
    with the susceptibility ``G`` of eq:epsilon_gamma), free of this
    galaxy's own shape.

    Parameters
    ----------
    d : float
        Intrinsic unweighted radius of the galaxy (eq:d_def), pixels.
    e_gal : (float, float)
        Intrinsic ellipticity (e1, e2) of the galaxy, ``|e| < 1``.
    g : float
        PSF radius (eq:pij_decomp), pixels.
    e_psf : (float, float)
        PSF ellipticity, ``|e| < 1``.
    gamma : (float, float)
        Lensing shear (gamma1, gamma2), applied before the PSF.
    phi : (2, 2) array_like, optional
        Camera distortion matrix (eq:phi_def), applied after the PSF; None
        for none.
    omega_star : float
        Star weight width, pixels.
    omega_min : float
        The galaxy weight is ``omega = max(omega_min, d')``, ``d'`` the
        observed unweighted radius (pixels), as the validity simulation's
        ``max(2, d)``.
    method : {"improved", "paper"}
        Passed to the PSF and correction functions.

    Returns
    -------
    dict
        ``image`` (the rendered galaxy, ``image[y, x]``, counts), ``star``
        (the rendered star), ``omega`` (pixels), ``dprime`` (observed
        unweighted radius, pixels), ``psf`` (the camera-corrected PSF
        moments table of the star), ``omega_g`` (pixels);
        ``stages``: a Table with one row per stage (``stage`` in "raw", "d",
        "d,a", "d,a,i"), columns ``e1, e2`` (measured), ``e1_ideal,
        e2_ideal``, ``e1_comb, e2_comb`` (see the module docstring),
        ``omega_g`` (pixels) and ``flags`` (the last stage's carries
        ``MOMENT_BREAKDOWN`` where :mod:`ksbcore.resolution` says so);
        ``resolution`` (``R``), ``predicted_error`` (the error on ``e`` the
        chain is expected to leave), ``breakdown`` (bool: that error exceeds
        the tolerance) and ``explanation`` (one sentence) of
        :mod:`ksbcore.resolution`;
        ``shear``: a Table with rows ``this galaxy`` (its ``e / G``, which
        holds its intrinsic shape), ``ring of 4`` (``<e> / <G>`` of the
        ring: the chain's estimate of the input shear) and ``ring of 4, exact
        moments`` (the same estimator on the exact weighted moments: what
        the estimator gives when every correction is perfect), columns
        ``estimate, G, gamma1, gamma2, gamma1_input, gamma2_input,
        gamma1_error, gamma2_error`` (estimate minus input).
    """
    A = np.eye(2) + (np.zeros((2, 2)) if phi is None else np.asarray(phi, float))
    L = np.array([[1 + gamma[0], gamma[1]], [gamma[1], 1 - gamma[0]]], float)
    turns = np.pi * np.arange(RING) / RING
    C_lensed = np.array([L @ _covariance(d, *_rotate_spinor(e_gal, t)) @ L.T for t in turns])
    P = _covariance(g, *e_psf)
    C_seen = C_lensed + P
    C_obs = A @ C_seen @ A.T
    P_obs = A @ P @ A.T
    dprime = np.sqrt(0.5 * np.trace(C_obs, axis1=1, axis2=2))
    omega = np.maximum(float(omega_min), dprime)

    half = int(np.ceil(6 * max(omega.max(), np.sqrt(np.linalg.eigvalsh(C_obs).max()))))
    images = _render_row(C_obs, half)
    star_half = int(np.ceil(6 * max(omega_star, np.sqrt(np.linalg.eigvalsh(P_obs).max()))))
    star = _render(P_obs, star_half)

    star_moments = measure_moments(star, [star_half], [star_half], omega_star)
    psf = psf_moments(star_moments, omega_star, method=method)
    phi_rows = None if phi is None else np.repeat(np.asarray(phi, float)[None], RING, axis=0)
    if phi_rows is not None:
        psf = correct_psf_distortion(psf, phi_rows[:1])
    centres = half + (2 * half + 1) * np.arange(RING)
    galaxies = measure_moments(images, centres, np.full(RING, half), omega)
    stages = correct_stages(galaxies, psf[np.zeros(RING, int)], phi=phi_rows, stages="dai", method=method)
    final = stages["dai"]
    omega_g = np.asarray(final["omega_g"], float)
    exact = Table(_exact_spinors(C_lensed, omega_g))
    exact["flags"] = np.zeros(RING, int)
    shear_table = _shear_rows(final, exact, gamma)

    R, predicted, bits = (float(v[0]) for v in table_breakdown(final[:1]))
    broken = bits != 0

    g2 = 0.5 * np.trace(P)
    ideal = {"raw": weighted_ellipticity(C_obs[0], omega[0]), "d": weighted_ellipticity(C_seen[0], omega[0]),
             "da": weighted_ellipticity(C_lensed[0] + g2 * np.eye(2), omega[0]),
             "dai": weighted_ellipticity(C_lensed[0], omega_g[0])}
    # eq:comb: e' = [1 - (g/d')^2] 2 gamma + (g/d')^2 e*, with 2 gamma -> e_L (+ e^phi for the
    # camera) and e* the observed star (PSF + camera); each stage removes one term.
    e_lensed = np.array(_ellipticity(C_lensed[0]))
    e_phi = np.array(_ellipticity(A @ A.T))
    e_p = np.array(_ellipticity(P))
    g_model = np.sqrt(g2)
    comb = {"raw": comb_model(dprime[0], g_model, e_p + e_phi, 0.5 * (e_lensed + e_phi)),
            "d": comb_model(dprime[0], g_model, e_p, 0.5 * e_lensed),
            "da": comb_model(dprime[0], g_model, 0.0, 0.5 * e_lensed),
            "dai": e_lensed}
    rows = []
    for stage in Stage:
        key = stage.key
        tab = stages[key]
        flags = int(tab["flags"][0]) | (F.MOMENT_BREAKDOWN if broken and stage is Stage.DAI else 0)
        rows.append((stage.title, float(tab["e1"][0]), float(tab["e2"][0]), *map(float, ideal[key]),
                     *map(float, comb[key]), float(tab["omega_g"][0]), flags))
    table = Table(rows=rows, names=("stage", "e1", "e2", "e1_ideal", "e2_ideal", "e1_comb", "e2_comb",
                                    "omega_g", "flags"))
    return {"image": images[:, :2 * half + 1], "star": star, "omega": float(omega[0]),
            "dprime": float(dprime[0]), "psf": psf, "stages": table, "omega_g": float(omega_g[0]),
            "resolution": R, "predicted_error": predicted, "breakdown": broken,
            "explanation": breakdown_explanation(R, predicted), "shear": shear_table}
