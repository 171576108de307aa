"""Star/galaxy separation on the stellar locus in size against magnitude.

Point sources all have the PSF's profile, so their half-light radius
``r50`` is the same at every magnitude bright enough to measure it: in a
plot of ``r50`` against magnitude they form a narrow horizontal locus (the
"stellar locus"), and galaxies lie above it.  Below the locus lie only
sources sharper than the PSF: hot pixels and cosmic-ray residuals.

1. The locus: among unsaturated detections with ``snr >= locus_snr``, the
   densest ``r50`` at the small end -- the mode of a histogram of 0.02 px
   bins (smoothed over 3 bins) below the median ``r50`` of those bright
   detections, or of all of them when there are few galaxies (a star field);
   its width is 1.4826 x the MAD of the bright detections within 0.15 px of
   the mode (at least ``min_width``).
2. Stars: ``snr >= star_snr`` and ``|r50 - locus| <= n_sigma * width``, or
   saturated.  Fainter sources are not called stars: their size is too
   noisy to tell them from small galaxies (section "Survey Strip" keeps
   every detection as a galaxy; d' cuts remove most faint stars later).
3. Artefacts: sharper than any star, ``r50 <`` :data:`MIN_STAR_R50` or
   ``sharp >`` :data:`MAX_SHARPNESS` (:func:`ksbcore.archival.detect.detect`), or
   ``r50 < locus - n_sigma * width_at_snr`` where the width grows as
   ``1 / snr`` below ``locus_snr``.
4. Galaxies: the rest.
"""

import dataclasses

import numpy as np

from .. import flags as F

__all__ = ["Locus", "stellar_locus", "classify", "MIN_STAR_R50", "MAX_SHARPNESS"]


@dataclasses.dataclass(frozen=True)
class Locus:
    """The stellar locus: ``r50`` (px), its width (px) and how many bright
    detections defined it (0: no locus found, nothing is called a star)."""

    r50: float
    width: float
    n: int


#: No star is sharper than this half-light radius, px: the WFPC2 PSF after
#: charge diffusion has r50 ~ 0.9-1.1 WF px (PC ~1.5 px); a hot pixel or a
#: cosmic ray's single pixel ~0.4-0.5 px.
MIN_STAR_R50 = 0.6
#: Largest fraction of its 3 x 3 core a star's brightest pixel holds: 99% of
#: the simulated WFPC2 stars are below 0.5, hot pixels and cosmic-ray
#: residuals mostly near 1 (tests/test_archival_prepare.py measures both).
MAX_SHARPNESS = 0.6


def stellar_locus(r50, snr, saturated, locus_snr=50.0, min_width=0.03):
    """Find the stellar locus (see the module docstring) among detections
    with ``r50 >= MIN_STAR_R50``.

    Returns
    -------
    Locus
    """
    r50, snr = np.asarray(r50, float), np.asarray(snr, float)
    bright = (snr >= locus_snr) & ~np.asarray(saturated, bool) & np.isfinite(r50) & (r50 >= MIN_STAR_R50)
    values = r50[bright]
    if values.size < 5:
        return Locus(float("nan"), float("nan"), 0)
    bins = np.arange(MIN_STAR_R50, max(values.max(), MIN_STAR_R50 + 0.2) + 0.04, 0.02)
    counts, edges = np.histogram(values, bins)
    smooth = np.convolve(counts, np.ones(3) / 3.0, mode="same")
    centres = 0.5 * (edges[1:] + edges[:-1])
    small = centres <= max(np.median(values), np.percentile(values, 25) + 0.1)
    if not small.any() or smooth[small].max() <= 0:
        small = np.ones_like(small)
    mode = centres[small][np.argmax(smooth[small])]
    near = values[np.abs(values - mode) < 0.15]
    centre = float(np.median(near))
    width = max(float(1.4826 * np.median(np.abs(near - centre))), min_width)
    return Locus(centre, width, int(near.size))


def classify(r50, snr, saturated, locus=None, star_snr=30.0, n_sigma=3.0, locus_snr=50.0, sharp=None):
    """Class of each detection: 'star', 'galaxy' or 'artefact', and its flag bits.

    Parameters
    ----------
    r50, snr : array_like
        Half-light radius (px) and Kron S/N (:func:`ksbcore.archival.detect.detect`).
    saturated : array_like of bool
        Detections with saturated pixels (always stars: only stars are that bright
        and compact in these exposures; their masks come from :mod:`.masks`).
    locus : Locus, optional
        Found from these detections when not given.
    sharp : array_like, optional
        Brightest pixel / 3 x 3 sum; above :data:`MAX_SHARPNESS` is an artefact.

    Returns
    -------
    kind : ndarray of str
    flags : ndarray of int64
        ``CLASSIFIED_STAR`` for stars, ``ARTEFACT`` for artefacts, and ``SATURATED``.
    locus : Locus
    """
    r50, snr = np.asarray(r50, float), np.asarray(snr, float)
    saturated = np.asarray(saturated, bool)
    locus = locus or stellar_locus(r50, snr, saturated, locus_snr)
    kind = np.full(r50.size, "galaxy", dtype="<U8")
    flags = np.zeros(r50.size, np.int64)
    if locus.n > 0:
        with np.errstate(invalid="ignore", divide="ignore"):
            width = locus.width * np.maximum(1.0, locus_snr / np.where(snr > 0, snr, 1e-3))
            star = (snr >= star_snr) & (np.abs(r50 - locus.r50) <= n_sigma * locus.width)
            artefact = ~star & ((r50 < locus.r50 - n_sigma * width) | (r50 < MIN_STAR_R50))
        kind[artefact] = "artefact"
        kind[star] = "star"
    else:
        kind[r50 < MIN_STAR_R50] = "artefact"
    if sharp is not None:
        with np.errstate(invalid="ignore"):
            kind[np.asarray(sharp, float) > MAX_SHARPNESS] = "artefact"
    kind[saturated] = "star"
    flags[kind == "star"] |= F.CLASSIFIED_STAR
    flags[kind == "artefact"] |= F.ARTEFACT
    flags[saturated] |= F.SATURATED
    return kind, flags, locus
