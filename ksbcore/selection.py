"""Star selection for the PSF model (paper section "Globular Clusters").

The physics of which stars may describe the PSF: saturation, signal-to-noise,
close neighbours and the light of farther neighbours
(:func:`neighbour_contamination`).  Stars are flagged (``STAR_REJECTED``),
never dropped.  Pixels: :mod:`ksbcore.conventions`.
"""

import numpy as np

from . import flags as F
from .manifest import SATURATION_KEYWORDS  # written once, with the manifest's saturation_dn

__all__ = ["select_stars", "neighbour_contamination", "used_for_psf", "SATURATION_KEYWORDS"]


def used_for_psf(stars):
    """The stars the PSF model is fitted to, as a boolean array: the
    pipeline's ``selected`` column (stars without any flag on the chips used,
    see :meth:`ksbcore.pipeline.Pipeline.psf_stars`), else the stars without
    any flag.  One rule for tab:stats, the profiles and the dashboard's whiskers.

    Parameters
    ----------
    stars : Table
        ``flags`` and optionally ``selected``.
    """
    if "selected" in stars.colnames:
        return np.asarray(stars["selected"], bool)
    return np.asarray(stars["flags"]) == 0


def _neighbour_pairs(x, y, chip, reach):
    """Index pairs ``(i, j)`` of objects of the same chip closer than
    ``reach`` pixels, and their separations (a sweep over x-sorted
    neighbours, vectorised per shift)."""
    n = len(x)
    first, second, dist = [], [], []
    if n < 2 or reach <= 0:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0)
    order = np.lexsort((x, chip))
    xs, ys, cs = x[order], y[order], chip[order]
    for shift in range(1, n):
        dx = xs[shift:] - xs[:-shift]
        candidates = (cs[shift:] == cs[:-shift]) & (dx < reach)
        if not candidates.any():
            break
        r = np.hypot(dx, ys[shift:] - ys[:-shift])
        hit = candidates & (r < reach)
        first.append(order[:-shift][hit])
        second.append(order[shift:][hit])
        dist.append(r[hit])
    if not first:
        return np.zeros(0, int), np.zeros(0, int), np.zeros(0)
    return np.concatenate(first), np.concatenate(second), np.concatenate(dist)


def _close_pairs(x, y, chip, separation):
    """True for objects with another object of the same chip closer than
    ``separation`` pixels."""
    close = np.zeros(len(x), bool)
    i, j, _ = _neighbour_pairs(x, y, chip, separation)
    close[i] = close[j] = True
    return close


def neighbour_contamination(x, y, chip, flux, d2, omega):
    r"""Estimated change of each star's weighted ellipticity by its neighbours.

    For a Gaussian PSF of variance ``sigma_p^2`` (from the star's own
    ``d^2 = (J11 + J22) / 2 = (sigma_p^-2 + omega^-2)^-1``, eq:w_Gaussian), the
    Gaussian weight of width ``omega`` times a neighbour of flux ``F_n`` at
    distance ``r`` is a Gaussian of mean ``r omega^2 / s^2`` and weight
    ``exp(-r^2 / 2 s^2)`` relative to the star's, ``s^2 = omega^2 +
    sigma_p^2``; to first order in the neighbours' light the star's
    ellipticity changes by

    .. math::  \delta e = \sum_n \frac{F_n}{F} \left(\frac{\omega^2}{s^2}\right)^2
               \frac{r_n^2}{2 d^2} \exp\left(-\frac{r_n^2}{2 s^2}\right).

    It ranks stars (a Gaussian PSF has no wings); it is not a correction.  At
    ``omega = 2`` px and ``d^2 = 0.70`` px^2 (stars on the WF chips) an equal
    neighbour gives 0.003 at 9.7 px, one ten times fainter at 8.3 px.

    Parameters
    ----------
    x, y, chip : arrays
        Positions (pixels) and chips of every catalogued object.
    flux : array
        Fluxes in any common unit (weighted fluxes are fine); a non-finite or
        non-positive flux counts as equal to the star's.
    d2 : array
        Weighted ``d^2 = (J11 + J22) / 2`` of each object (the ``d2`` column
        of :func:`ksbcore.measure_moments`), pixels^2; only the star's own
        enters its estimate.
    omega : float
        Weight width, pixels.

    Returns
    -------
    ndarray
        ``delta e`` per object (0 for isolated ones).
    """
    x, y, chip = np.asarray(x, float), np.asarray(y, float), np.asarray(chip)
    flux, d2 = np.asarray(flux, float), np.asarray(d2, float)
    w2 = float(omega) ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        good_d2 = np.isfinite(d2) & (d2 > 0) & (d2 < w2)
        sigma_p2 = np.where(good_d2, 1.0 / (1.0 / np.where(good_d2, d2, 1.0) - 1.0 / w2), 0.0)
    s2 = w2 + sigma_p2
    d2_ref = np.where(good_d2, d2, w2 / 2)
    # beyond 6 s a neighbour 1e6 times brighter adds < 1e-3
    i, j, r = _neighbour_pairs(x, y, chip, 6.0 * np.sqrt(s2.max(initial=w2)))
    good_flux = np.isfinite(flux) & (flux > 0)
    contamination = np.zeros(len(x))
    for star, other in ((i, j), (j, i)):
        ratio = np.where(good_flux[star] & good_flux[other],
                         flux[other] / np.where(good_flux[star], flux[star], 1.0), 1.0)
        np.add.at(contamination, star, ratio * (w2 / s2[star]) ** 2 * r**2 / (2 * d2_ref[star])
                  * np.exp(-r**2 / (2 * s2[star])))
    return contamination


def _peak(image, x, y, half=2):
    """Brightest pixel within ``half`` pixels of each (x, y)."""
    ny, nx = image.shape
    off = np.arange(-half, half + 1)
    ix = np.clip(np.rint(np.nan_to_num(x)).astype(int)[:, None, None] + off[None, None, :], 0, nx - 1)
    iy = np.clip(np.rint(np.nan_to_num(y)).astype(int)[:, None, None] + off[None, :, None], 0, ny - 1)
    return np.nanmax(image[iy, ix].reshape(len(x), -1), axis=1)


def _saturation_level(header, meta=None):
    """Saturation level in the image's units: a header keyword
    (:data:`SATURATION_KEYWORDS`), else the field's manifest metadata
    ``saturation_dn`` (as the simulator writes it), else none (inf)."""
    for key in SATURATION_KEYWORDS:
        if header is not None and key in header:
            try:
                return float(header[key])
            except (TypeError, ValueError):
                continue
    try:
        return float((meta or {}).get("saturation_dn", np.inf))
    except (TypeError, ValueError):
        return np.inf


def select_stars(stars, catalogue, images, params, meta=None):
    """Star selection for the PSF model (section "Globular Clusters").

    Rejects (sets ``STAR_REJECTED``, never drops) stars that are saturated
    (catalogue ``saturated`` column, a non-zero catalogue ``flags`` column, or
    a peak above ``saturation_fraction`` of the saturation level of the
    header or of the field's ``meta["saturation_dn"]``),
    faint (weighted-flux S/N below ``star_snr_min``), confused (a catalogue
    neighbour within ``star_min_separation`` pixels, or neighbours that change
    its ellipticity by more than ``star_max_contamination`` by the estimate
    of :func:`neighbour_contamination`) or badly measured (any other flag
    bit).

    Returns
    -------
    flags, snr : ndarray
        The stars' flags with ``STAR_REJECTED`` added, and their S/N.
    """
    flags = np.asarray(stars["flags"], np.int64).copy()
    reject = flags != 0
    if "saturated" in catalogue.colnames:
        reject |= np.asarray(catalogue["saturated"], bool)
    if "flags" in catalogue.colnames:
        reject |= np.asarray(catalogue["flags"]) != 0
    x_in, y_in = np.asarray(catalogue["x"], float), np.asarray(catalogue["y"], float)
    chip = np.asarray(catalogue["chip"], int)
    for c, im in images.items():
        rows = np.flatnonzero(chip == c)
        level = _saturation_level(getattr(im, "header", None), meta)
        if rows.size and np.isfinite(level):
            reject[rows] |= _peak(np.asarray(getattr(im, "data", im), float), x_in[rows], y_in[rows]) \
                >= params.saturation_fraction * level
    with np.errstate(invalid="ignore", divide="ignore"):
        snr = np.asarray(stars["flux"], float) / np.asarray(stars["flux_err"], float)
    snr = np.where(np.asarray(stars["flux_err"], float) == 0, np.inf, snr)
    reject |= ~(snr >= params.star_snr_min)
    reject |= _close_pairs(x_in, y_in, chip, params.star_min_separation)
    reject |= neighbour_contamination(x_in, y_in, chip, stars["flux"], stars["d2"], params.omega_star) \
        > params.star_max_contamination
    return flags | np.where(reject, F.STAR_REJECTED, 0), snr

