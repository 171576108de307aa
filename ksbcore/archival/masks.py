"""Pixel masks of a combined WFPC2 chip and the objects they touch.

(Also the filled pixels of an object's core, :func:`filled_core_flags`.)

A chip's mask is an integer image whose bits are the :mod:`ksbcore.flags`
reasons themselves, so that an object's flags are the OR of the mask over
its measurement stamp:

- ``DQ_BAD_PIXEL``: bad in the data-quality file, or no usable exposure;
- ``SATURATED``: saturated pixels;
- ``NEAR_SATURATED_STAR``: a disc about each saturated star, radius
  ``4 + 1.5 sqrt(N_sat)`` px (``N_sat`` its saturated pixels): the wings the
  PSF model cannot subtract;
- ``BLEED_COLUMN``: each column a saturated star bled along, from 5 px
  before to 5 px after its saturated run, and the columns either side;
- ``DIFFRACTION_SPIKE``: the four spikes of the OTA spider, along the chip
  diagonals (the spider is at 45 deg to the WF chips' axes: Tiny Tim's
  ``.pup`` files, chip rotation 45 deg relative to the OTA), length
  ``10 + 4 sqrt(N_sat)`` px (at most 200), 5 px wide;
- ``CHIP_EDGE``: the ``edge_px`` outermost rows and columns;
- ``VIGNETTED``: the pyramid's shadow, the first
  :data:`ksbcore.wfpc2.VIGNETTED_EDGE_PX` rows and columns (x or y < 50).
"""

import numpy as np
from scipy.ndimage import label

from .. import flags as F
from ..wfpc2 import VIGNETTED_EDGE_PX

__all__ = ["chip_mask", "object_flags", "MASK_BITS", "masked_fraction", "core_pixels", "filled_core_flags",
           "MAX_FILLED_CORE_PIXELS"]

MASK_BITS = (F.DQ_BAD_PIXEL, F.SATURATED, F.NEAR_SATURATED_STAR, F.BLEED_COLUMN, F.DIFFRACTION_SPIKE,
             F.CHIP_EDGE, F.VIGNETTED)
#: Mask bits that make an object unusable (all of them).
REJECT_BITS = int(np.bitwise_or.reduce(MASK_BITS))


def chip_mask(shape, bad=None, saturated=None, edge_px=3, vignetted_px=VIGNETTED_EDGE_PX):
    """The mask of one chip.

    Parameters
    ----------
    shape : (int, int)
    bad : ndarray of bool, optional
        Bad or empty pixels.
    saturated : ndarray of bool, optional
        Saturated pixels of the combined image.  Each 8-connected region of
        them is one saturated star: its core and the bleed trail running from
        it along the columns (sep's deblending cuts a trail into several
        objects; each piece taken for a star put a halo and spikes on every
        piece).  Its centre weights each pixel by the square of the width of
        its row of the region, so that the core, wider than the one- to
        three-column trail, dominates.
    edge_px, vignetted_px : int
        Widths of the chip-edge and vignetted strips.

    Returns
    -------
    mask : ndarray of int64
    stars : list of (x, y, n_saturated)
        The saturated stars found.
    """
    ny, nx = shape
    mask = np.zeros(shape, np.int64)
    if bad is not None:
        mask[np.asarray(bad, bool)] |= F.DQ_BAD_PIXEL
    mask[:edge_px, :] |= F.CHIP_EDGE
    mask[-edge_px:, :] |= F.CHIP_EDGE
    mask[:, :edge_px] |= F.CHIP_EDGE
    mask[:, -edge_px:] |= F.CHIP_EDGE
    mask[:vignetted_px, :] |= F.VIGNETTED
    mask[:, :vignetted_px] |= F.VIGNETTED
    stars = []
    if saturated is None or not np.any(saturated):
        return mask, stars
    saturated = np.asarray(saturated, bool)
    mask[saturated] |= F.SATURATED
    labels, _ = label(saturated, structure=np.ones((3, 3), int))
    yy, xx = np.nonzero(saturated)
    ids = labels[yy, xx]
    for star in np.unique(ids):
        sel = ids == star
        xs, ys = xx[sel], yy[sel]
        n = xs.size
        rows, width = np.unique(ys, return_counts=True)
        w = width[np.searchsorted(rows, ys)].astype(float) ** 2
        x0, y0 = float(np.sum(w * xs) / w.sum()), float(np.sum(w * ys) / w.sum())
        stars.append((x0, y0, n))
        _disc(mask, x0, y0, 4.0 + 1.5 * np.sqrt(n), F.NEAR_SATURATED_STAR)
        for column in np.unique(xs):
            run = ys[xs == column]
            lo, hi = max(run.min() - 5, 0), min(run.max() + 6, ny)
            mask[lo:hi, max(column - 1, 0):min(column + 2, nx)] |= F.BLEED_COLUMN
        _spikes(mask, x0, y0, min(10.0 + 4.0 * np.sqrt(n), 200.0), 2.5, F.DIFFRACTION_SPIKE)
    return mask, stars


def _box(mask, x0, y0, half):
    ny, nx = mask.shape
    xa, xb = int(max(np.floor(x0 - half), 0)), int(min(np.ceil(x0 + half) + 1, nx))
    ya, yb = int(max(np.floor(y0 - half), 0)), int(min(np.ceil(y0 + half) + 1, ny))
    yy, xx = np.mgrid[ya:yb, xa:xb]
    return (slice(ya, yb), slice(xa, xb)), xx - x0, yy - y0


def _disc(mask, x0, y0, radius, bit):
    window, dx, dy = _box(mask, x0, y0, radius)
    mask[window] |= np.where(dx ** 2 + dy ** 2 <= radius ** 2, bit, 0)


def _spikes(mask, x0, y0, length, half_width, bit):
    window, dx, dy = _box(mask, x0, y0, length / np.sqrt(2.0))
    u, v = (dx + dy) / np.sqrt(2.0), (dx - dy) / np.sqrt(2.0)
    on = ((np.abs(v) <= half_width) & (np.abs(u) <= length)) | ((np.abs(u) <= half_width) & (np.abs(v) <= length))
    mask[window] |= np.where(on, bit, 0)


def object_flags(mask, x, y, half, bits=MASK_BITS):
    """OR of the mask ``bits`` within ``half`` px (a box) of each object.

    Vectorised with one summed-area table per bit: the count of each bit's
    pixels in every object's box at once.

    Parameters
    ----------
    mask : ndarray of int
    x, y : array_like
        0-based pixels.
    half : array_like or float
        Half-size of each object's box, px.
    bits : sequence of int
        The mask bits to look for.

    Returns
    -------
    ndarray of int64
    """
    x, y = np.asarray(x, float), np.asarray(y, float)
    half = np.broadcast_to(np.asarray(half, float), x.shape)
    ny, nx = mask.shape
    xa = np.clip(np.floor(x - half + 0.5).astype(int), 0, nx)
    xb = np.clip(np.floor(x + half + 0.5).astype(int) + 1, 0, nx)
    ya = np.clip(np.floor(y - half + 0.5).astype(int), 0, ny)
    yb = np.clip(np.floor(y + half + 0.5).astype(int) + 1, 0, ny)
    out = np.zeros(x.size, np.int64)
    for bit in bits:
        plane = (mask & bit) != 0
        if not plane.any():
            continue
        table = np.zeros((ny + 1, nx + 1), np.int64)
        table[1:, 1:] = np.cumsum(np.cumsum(plane, axis=0), axis=1)
        count = table[yb, xb] - table[ya, xb] - table[yb, xa] + table[ya, xa]
        out[count > 0] |= bit
    return out


def masked_fraction(mask, bits=REJECT_BITS):
    """Fraction of the chip's pixels with any of ``bits`` set."""
    return float(np.mean((np.asarray(mask) & bits) != 0)) if np.size(mask) else 0.0


def core_pixels(pixels, x, y):
    """How many of the 3 x 3 core pixels of each object are set in ``pixels`` (0-9)."""
    flagged = np.asarray(pixels, bool).astype(np.int64)
    ny, nx = flagged.shape
    ix = np.clip(np.rint(np.nan_to_num(x)).astype(int), 0, nx - 1)
    iy = np.clip(np.rint(np.nan_to_num(y)).astype(int), 0, ny - 1)
    padded = np.pad(flagged, 1)
    return sum(padded[iy + 1 + dy, ix + 1 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1))


#: Filled pixels (no clean sample: DQ-bad in every exposure, or coincident
#: cosmic rays) that a galaxy's 3 x 3 core may hold and still be measured.
#: A pixel filled with the mean of its neighbours changes the omega = 2 px
#: ellipticity of a Gaussian of sigma 1.2 px (d' ~ 1 px, the smallest of the
#: lensing sample) by at most 0.016, of sigma 1.6 px by 0.006
#: (tests/test_archival_units.py), in a direction set by where the pixel
#: falls, not by the shear: noise of ~0.05 of the shape noise (0.3) per
#: galaxy, adding 0.3% to its variance, and no bias.  More than two, the
#: centroid itself is in doubt.  A star (sigma ~0.9 px: up to 0.03 a pixel,
#: and the PSF model wants 1e-3) may hold none.
MAX_FILLED_CORE_PIXELS = 2


def filled_core_flags(detections, kind):
    """``DQ_BAD_PIXEL`` / ``COSMIC_RAY`` for objects whose core holds filled
    pixels of that cause: any for a star, more than
    :data:`MAX_FILLED_CORE_PIXELS` in all for anything else."""
    if "bad_core" not in detections.colnames:
        return np.zeros(len(detections), np.int64)
    bad, coincident = np.asarray(detections["bad_core"]), np.asarray(detections["coincident_core"])
    spoilt = np.where(np.asarray(kind) == "star", bad + coincident > 0, bad + coincident > MAX_FILLED_CORE_PIXELS)
    return np.where(spoilt & (bad > 0), F.DQ_BAD_PIXEL, 0) | np.where(spoilt & (coincident > 0), F.COSMIC_RAY, 0)
