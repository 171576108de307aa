"""Moments of every catalogue object of a field, on its chip, after the sky.

The field measurement shared by the star fields, the galaxy pointings
(:mod:`ksbcore.pointing`) and ``ksbcore measure``: per chip, the sky level
and the pixel noise are estimated robustly (:func:`sky_and_noise`), the sky is
subtracted and :func:`ksbcore.moments.measure_moments` measures every object
with errors from that noise.  Pixels: :mod:`ksbcore.conventions`.
"""

import numpy as np

from .errors import DataError
from .moments import measure_moments
from .tables import stack

__all__ = ["measure_field", "sky_and_noise"]


def _image_arrays(images):
    return {int(c): np.asarray(getattr(im, "data", im), dtype=float) for c, im in images.items()}


def sky_and_noise(image):
    """Sky level and pixel-noise rms of a sparse image, image units.

    The median and 1.4826 x the median absolute deviation of every 4th pixel
    along x and y, recomputed twice without the pixels more than 3 sigma above the
    sky (the objects).  For a sky-subtracted or noiseless image the sky is ~0
    and subtracting it changes nothing.
    """
    sample = image[::4, ::4].ravel()  # 40,000 pixels of a WFPC2 chip: ample for a median
    sample = sample[np.isfinite(sample)]
    if sample.size == 0:
        return 0.0, 0.0
    sky, sigma = np.median(sample), 1.4826 * np.median(np.abs(sample - np.median(sample)))
    for _ in range(2):
        kept = sample[sample < sky + 3 * sigma] if sigma > 0 else sample
        if kept.size == 0:
            break
        sky = np.median(kept)
        sigma = 1.4826 * np.median(np.abs(kept - sky))
    return float(sky), float(sigma)


def _chip_sky_and_noise(image, array):
    """:func:`sky_and_noise` of a chip, kept on a :class:`ksbcore.io.ChipImage`
    (its ``derived``) so that it is computed once per image."""
    derived = getattr(image, "derived", None)
    if derived is None:
        return sky_and_noise(array)
    if "sky_and_noise" not in derived:
        derived["sky_and_noise"] = sky_and_noise(array)
    return derived["sky_and_noise"]


def _chip_rows(catalogue, images, name):
    chips = np.asarray(catalogue["chip"], int)
    unknown = sorted(set(np.unique(chips).tolist()) - set(images))
    if unknown:
        raise DataError(f"{name}: catalogue chip(s) {unknown} not in the image (has {sorted(images)})")
    return {c: np.flatnonzero(chips == c) for c in images if np.any(chips == c)}


def measure_field(images, catalogue, omega, name="catalogue", *, noise=None, measure_chip=None):
    """Moments of every catalogue object on its chip, in catalogue order, after
    subtracting each chip's sky, with pixel-noise errors.

    Parameters
    ----------
    images : dict of int -> ChipImage or 2-D array
        Chip number -> image.
    catalogue : Table
        ``x, y`` (0-based pixels), ``chip``; ``id, mag, area, kind`` are copied.
    omega : float or array
        Weight width per object, pixels.
    name : str
        For error messages.
    noise : float or None
        Pixel-noise rms, image units; None: each chip's robust estimate
        (:func:`sky_and_noise`), which also gives the sky subtracted.
    measure_chip : callable, optional
        ``measure_chip(chip, image, x, y, omega, variance) -> Table`` measures
        one chip's objects on its sky-subtracted image (default
        :func:`ksbcore.measure_moments`; the exact method deconvolves instead).

    Returns
    -------
    Table
        :func:`ksbcore.measure_moments` columns plus ``chip``, ``sky`` and
        ``noise`` (image units).
    """
    if measure_chip is None:
        def measure_chip(chip, image, x, y, omega, variance):
            return measure_moments(image, x, y, omega, variance=variance)
    arrays = _image_arrays(images)
    omega = np.broadcast_to(np.asarray(omega, float), (len(catalogue),))
    pieces, order = [], []
    for chip, rows in _chip_rows(catalogue, arrays, name).items():
        sky, sigma = _chip_sky_and_noise(images[chip], arrays[chip])
        sigma = sigma if noise is None else float(noise)
        table = measure_chip(chip, arrays[chip] - sky, np.asarray(catalogue["x"], float)[rows],
                             np.asarray(catalogue["y"], float)[rows], omega[rows], sigma**2)
        table["chip"] = np.full(rows.size, chip)
        table["sky"] = np.full(rows.size, sky)
        table["noise"] = np.full(rows.size, sigma)
        pieces.append(table)
        order.append(rows)
    if not pieces:
        raise DataError(f"{name}: no objects on any chip")
    out = stack(pieces, np.argsort(np.concatenate(order), kind="stable"))
    for col in ("id", "mag", "area", "kind"):
        if col in catalogue.colnames:
            out[col] = catalogue[col]
    return out

