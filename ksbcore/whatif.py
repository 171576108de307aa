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

Conventions: :mod:`ksbcore.conventions`.
"""

import numpy as np
from astropy.table import Table

from .correct import correct_stages
from .diagnostics import comb_model
from .moments import measure_moments
from .psf import correct_psf_distortion, psf_moments
from .vocabulary import Stage

__all__ = ["what_if", "weighted_ellipticity"]
FLUX = 1.0e4  # counts of the rendered galaxy and star (noiseless)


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


def what_if(d, e_gal=(0.0, 0.0), g=0.9, e_psf=(0.05, 0.0), gamma=(0.05, 0.0), *, phi=None,
            omega_star=2.0, omega_min=2.0, method="improved"):
    """Render, measure and correct one Gaussian galaxy; compare with closed forms.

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
        moments table of the star), and ``stages``: a Table with one row per
        stage (``stage`` in "raw", "d", "d,a", "d,a,i"), columns ``e1, e2``
        (measured), ``e1_ideal, e2_ideal``, ``e1_comb, e2_comb`` (see the
        module docstring), ``omega_g`` (pixels) and ``flags``.
    """
    A = np.eye(2) + (np.zeros((2, 2)) if phi is None else np.asarray(phi, float))
    L = np.array([[1 + gamma[0], gamma[1]], [gamma[1], 1 - gamma[0]]], float)
    C_lensed = L @ _covariance(d, *e_gal) @ L.T
    P = _covariance(g, *e_psf)
    C_seen = C_lensed + P
    C_obs = A @ C_seen @ A.T
    P_obs = A @ P @ A.T
    dprime = float(np.sqrt(0.5 * np.trace(C_obs)))
    omega = max(float(omega_min), dprime)

    half = int(np.ceil(6 * max(omega, np.sqrt(np.linalg.eigvalsh(C_obs).max()))))
    image = _render(C_obs, half)
    star_half = int(np.ceil(6 * max(omega_star, np.sqrt(np.linalg.eigvalsh(P_obs).max()))))
    star = _render(P_obs, star_half)

    star_moments = measure_moments(star, [star_half], [star_half], omega_star)
    psf = psf_moments(star_moments, omega_star, method=method)
    phi_rows = None if phi is None else np.asarray(phi, float)[None]
    if phi_rows is not None:
        psf = correct_psf_distortion(psf, phi_rows)
    galaxy = measure_moments(image, [half], [half], omega)
    stages = correct_stages(galaxy, psf, phi=phi_rows, stages="dai", method=method)

    g2 = 0.5 * np.trace(P)
    omega_g = float(np.asarray(stages["dai"]["omega_g"])[0])
    ideal = {"raw": weighted_ellipticity(C_obs, omega), "d": weighted_ellipticity(C_seen, omega),
             "da": weighted_ellipticity(C_lensed + g2 * np.eye(2), omega),
             "dai": weighted_ellipticity(C_lensed, omega_g)}
    # eq:comb: e' = [1 - (g/d')^2] 2 gamma + (g/d')^2 e*, with 2 gamma -> e_L (+ e^phi for the
    # camera) and e* the observed star (PSF + camera); each stage removes one term.
    e_lensed = np.array(_ellipticity(C_lensed))
    e_phi = np.array(_ellipticity(A @ A.T))
    e_p = np.array(_ellipticity(P))
    g_model = np.sqrt(g2)
    comb = {"raw": comb_model(dprime, g_model, e_p + e_phi, 0.5 * (e_lensed + e_phi)),
            "d": comb_model(dprime, g_model, e_p, 0.5 * e_lensed),
            "da": comb_model(dprime, g_model, 0.0, 0.5 * e_lensed),
            "dai": e_lensed}
    rows = []
    for stage in Stage:
        key = stage.key
        tab = stages[key]
        rows.append((stage.title, float(tab["e1"][0]), float(tab["e2"][0]), *map(float, ideal[key]),
                     *map(float, comb[key]), float(tab["omega_g"][0]), int(tab["flags"][0])))
    table = Table(rows=rows, names=("stage", "e1", "e2", "e1_ideal", "e2_ideal", "e1_comb", "e2_comb",
                                    "omega_g", "flags"))
    return {"image": image, "star": star, "omega": omega, "dprime": dprime, "psf": psf, "stages": table,
            "omega_g": omega_g}
