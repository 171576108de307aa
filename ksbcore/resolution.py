"""Where the moment corrections break down: the resolution of a corrected galaxy.

The isotropic correction (eq:jij_icorrection) subtracts ``g_omega^2 I`` from the
moments left by the anisotropic correction, ``J'`` (weight ``omega``), and
rescales them: ``J = (g/g_omega)^4 (J' - g_omega^2 I)``.  The ellipticity
(eq:epsilon_def) therefore grows by ``1/R`` with the *resolution*

.. math::
    R \\equiv 1 - \\frac{2 g_\\omega^2}{\\mathrm{tr} J'}
      = \\frac{s^2\\, \\mathrm{tr} J}{s^2\\, \\mathrm{tr} J + 2 g_\\omega^2},
    \\qquad s = (g_\\omega / g)^2,

(0 for a point source, 1 without a PSF): ``e = e' / R`` once the PSF
anisotropy is removed, and every error left in ``J'`` is amplified by
``1/R - 1`` on the way.  ``validation/breakdown.py`` renders Gaussian galaxies
in Gaussian PSFs (the teaching view's, :func:`ksbcore.whatif.what_if`) and
measures the error ``|Delta e|`` of the corrected ellipticity against the
closed form over galaxy size, ellipticity and position angle, PSF size and
PSF ellipticity (results in ``validation/results/breakdown.ecsv``).  Two
errors are left in ``J'``, and both come out amplified by ``1/R - 1``:

- the residual of the anisotropic correction, second order in ``P^a``
  (eq:jij_acorrection): ``|Delta e| <= |e^p|^2 (A0 + A1 |e|) (1/R - 1)``
  over the study's grid (``|e^p|`` the PSF ellipticity of eq:pij_decomp,
  ``|e|`` the corrected ellipticity).  For a round Gaussian PSF stage ``a``
  does nothing and stage ``i`` is exact, so the chain stays right down to
  ``R`` of 0.005: ``R`` alone does not say where the chain fails;
- the PSF measured from a star sampled at pixel centres: its radius comes out
  too small by the fraction ``b(g) = B0 exp(-B1 g^2)`` (``g`` in pixels: 2% at
  0.6 px, 5e-4 at 0.8 px, 5e-5 at 0.9 px), which moves ``R`` by
  ``2 (1 - R) b`` and so ``e`` by ``2 |e| b (1/R - 1)``; and its ellipticity
  ``|e^p|`` too large by ``6 b`` to ``15 b`` (relative) for g of 0.4 to 0.7 px,
  where ``b`` matters (``C = 10``), which the anisotropic correction passes on
  as ``C |e^p| b (1/R - 1)``.

:func:`predicted_error` is the sum, and a galaxy is flagged
``MOMENT_BREAKDOWN`` where it exceeds :data:`TOLERANCE` (or ``R <= 0``: the PSF
correction removed the whole size).  ``B0, B1`` are a least-squares fit of
``ln b`` against ``g^2`` and ``C`` a round value of the measured ratio of the
two biases (the star alone); ``A0, A1`` are round values for which no galaxy of the grid
with ``|Delta e| > TOLERANCE`` goes unflagged;
the study prints how well the flag separates the galaxies beyond the
tolerance from those within it (and, for comparison, thresholds on ``R``
alone).

Everything is computed from a corrected table alone (:func:`ksbcore.correct`:
``d2, e1, e2, omega, psf_g, psf_e1, psf_e2``; :func:`table_breakdown`), so it
can be evaluated on any galaxy of the chain; on a non-Gaussian PSF (the WFPC2
optics) the chain has further errors of its own (section "validity",
``validation/validity.py``), which this criterion does not bound.
"""

import numpy as np

from . import flags as fl

__all__ = ["TOLERANCE", "A0", "A1", "B0", "B1", "C", "resolution", "sampling_bias", "predicted_error",
           "breakdown_mask", "table_breakdown", "breakdown_explanation"]

#: Error of the corrected ellipticity against the exact one, ``|Delta e|``,
#: above which the moment chain is said to break down (dimensionless).
TOLERANCE = 0.01
#: The anisotropic residual's envelope ``|e^p|^2 (A0 + A1 |e|)`` (module docstring).
A0, A1 = 0.03, 0.2
#: The sampled PSF's relative radius bias ``B0 exp(-B1 g^2)``, ``g`` in pixels, and its
#: relative ellipticity bias ``C`` times that.
B0, B1, C = 2.48, 13.2, 10.0


def _column(table, name):
    return np.asarray(table[name], dtype=float)


def resolution(d2, omega, g):
    """Resolution ``R`` (module docstring), dimensionless.

    Parameters
    ----------
    d2 : array_like
        ``(J11 + J22) / 2`` of the isotropically corrected moments (weighted
        with ``omega_g``; the ``d2`` column of :func:`ksbcore.correct`,
        ``d2_final`` of the pipeline's galaxies), pixels^2.
    omega : array_like
        The weight the galaxy was measured with, pixels.
    g : array_like
        PSF radius (eq:pij_decomp), pixels.

    Returns
    -------
    ndarray
        ``R``; NaN where a value is not finite.

    Examples
    --------
    A galaxy of d = g = omega = 1 px: its observed moments are
    ``J' = (1/2 + 1)^-1 I = (2/3) I`` (eq:d_obs, weighted), so
    ``R = 1 - 2 (1/2) / (4/3) = 1/4``; its corrected moments, weighted with
    ``omega_g^2 = 2``, are ``(1 + 1/2)^-1 I = (2/3) I``:

    >>> float(resolution(2 / 3, 1.0, 1.0))
    0.25
    """
    g2 = np.asarray(g, dtype=float) ** 2
    omega2 = np.asarray(omega, dtype=float) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        g_w2 = g2 * omega2 / (g2 + omega2)
        s = np.where(g2 > 0, g_w2 / np.where(g2 > 0, g2, 1.0), 1.0)
        kept = 2 * s**2 * np.asarray(d2, dtype=float)
        return kept / (kept + 2 * g_w2)


def sampling_bias(g):
    """Relative error ``b(g) = B0 exp(-B1 g^2)`` of the PSF radius ``g``
    (pixels) measured from a star sampled at pixel centres (module docstring)."""
    return B0 * np.exp(-B1 * np.asarray(g, dtype=float) ** 2)


def predicted_error(R, e_psf, e, g):
    """The error the moment chain is expected to leave on the corrected
    ellipticity, an upper envelope of ``|Delta e|`` (module docstring).

    .. math::
        \\left(\\frac1R - 1\\right) \\left[|e^p|^2 (A_0 + A_1 |e|) + (2 |e| + C |e^p|)\\, b(g)\\right]

    Parameters
    ----------
    R : array_like
        Resolution (:func:`resolution`).
    e_psf, e : array_like
        ``|e^p|``, the PSF ellipticity, and ``|e|``, the corrected one.
    g : array_like
        PSF radius, pixels.

    Returns
    -------
    ndarray
        ``+inf`` where ``R <= 0``; NaN where an input is not finite.
    """
    R, e_psf, e = (np.asarray(v, dtype=float) for v in (R, e_psf, e))
    with np.errstate(invalid="ignore", divide="ignore"):
        growth = 1.0 / R - 1.0
        error = growth * (e_psf**2 * (A0 + A1 * e) + (2 * e + C * e_psf) * sampling_bias(g))
        return np.where(R <= 0, np.inf, error)


def breakdown_mask(error, tolerance=TOLERANCE):
    """True where the predicted error exceeds ``tolerance`` (``+inf`` included);
    False where it is NaN (such rows carry their own flags)."""
    with np.errstate(invalid="ignore"):
        return np.asarray(error, dtype=float) > tolerance


def table_breakdown(corrected, *, d2="d2", e1="e1", e2="e2", tolerance=TOLERANCE):
    """``R``, the predicted error and ``flags.MOMENT_BREAKDOWN`` (or 0, int64)
    of a corrected table.

    Parameters
    ----------
    corrected : astropy.table.Table or dict of arrays
        The isotropically corrected stage: ``omega, psf_g, psf_e1, psf_e2``,
        the corrected ``d2`` (pixels^2) and ``e1, e2`` in the columns named
        by ``d2``, ``e1``, ``e2`` (the defaults for :func:`ksbcore.correct`;
        ``"d2_final", "e1_dai", "e2_dai"`` for the pipeline's galaxies).
    """
    g = _column(corrected, "psf_g")
    R = resolution(_column(corrected, d2), _column(corrected, "omega"), g)
    error = predicted_error(R, np.hypot(_column(corrected, "psf_e1"), _column(corrected, "psf_e2")),
                            np.hypot(_column(corrected, e1), _column(corrected, e2)), g)
    bits = np.where(breakdown_mask(error, tolerance), fl.MOMENT_BREAKDOWN, 0).astype(np.int64)
    return R, error, bits


def breakdown_explanation(R, error):
    """One sentence, for a user, on one galaxy's resolution ``R`` and
    :func:`predicted_error` ``error``.

    >>> breakdown_explanation(0.005, 0.2).split(":")[0]
    'The moment corrections break down here'
    """
    R, error = float(R), float(error)
    growth = (f"the isotropic correction keeps {100 * R:.1f}% of the observed size and multiplies every error "
              f"left in the moments by 1/R - 1 = " + (f"{1 / R - 1:.3g}" if R > 0 else "infinity"))
    if R > 0 and not error > TOLERANCE:
        return (f"Inside the moment chain's regime: {growth}, and the error it predicts on e "
                f"(ksbcore.resolution) is {error:.4f} <= {TOLERANCE}.")
    return (f"The moment corrections break down here: {growth}, so the residual of the anisotropic correction "
            f"(second order in the PSF ellipticity) and the pixel sampling's error on the PSF size grow to an "
            f"expected |Delta e| of {error:.3g} > {TOLERANCE} (ksbcore.resolution). "
            f"A galaxy this small against its PSF cannot be corrected by moments.")
