"""The whole RRG chain on a data set, every stage kept, cached for cheap re-runs.

::

    star fields  --measure (omega_*)--> star moments --psf_moments, camera correction,
                 selection--> PSF stars --PSFFieldModel.fit--> PSF model per chip
    galaxy field --measure (weight rule)--> galaxy moments --correct d, a, i
                 (PSF model, camera phi)--> corrected catalogue, every stage
    corrected catalogue --subsamples, chip averages, shear--> stats.ecsv, shear.ecsv

Caching
    :class:`Pipeline` keeps each intermediate in a dict keyed on the few
    parameters it depends on (field names, floats, ints, strings), never on
    arrays.  Measurements are cached apart from corrections: a new ``e_max``,
    size bound or ``radial_bins`` re-measures and re-corrects nothing; a new
    ``fit_order`` re-fits the PSF model and re-corrects, but measures nothing;
    only ``omega_star`` (stars) and the weight-rule parameters (galaxies)
    re-measure.  Returned tables are shared with the cache: treat them as
    read-only (copy before changing them).

Pure per-pointing work
    :func:`process_pointing` (= :func:`measure_pointing` then
    :func:`correct_pointing`) is a pure function of one pointing's images,
    catalogue, the PSF model and :class:`Params`, so pointings could be mapped
    over a dask cluster without changing anything here.

Conventions (pixels, e, gamma, rotated e) are in :mod:`ksbcore.conventions`.
"""

import collections
import dataclasses
import json
import threading
from pathlib import Path

import numpy as np
from astropy.table import Table, vstack

from . import diagnostics as dg
from . import flags as F
from .errors import DataError
from .archival.lensing import write_shear_catalogue
from .io import Dataset, load_dataset, write_table

__all__ = ["Params", "Pipeline", "Result", "measure_pointing", "correct_pointing", "process_pointing",
           "run_to_directory", "sample_data_path", "STAGES", "DISTORTION_NONE"]

#: Correction stages kept for every galaxy: label -> column suffix.
STAGES = {"": "", "d": "_d", "d,a": "_da", "d,a,i": "_dai"}
#: ``Params.distortion`` value that switches the camera-distortion correction off.
DISTORTION_NONE = "none"
#: Header keywords that may give an image's saturation level (image units).
SATURATION_KEYWORDS = ("SATURATE", "SATLEVEL", "ATODSAT")
#: Spacing of the grids of the camera-distortion and PSF-model tables, pixels.
GRID_STEP = 50
#: Entries kept per kind of cached intermediate (least recently used dropped).
CACHE_PER_KIND = 16
_WEIGHT_RULES = ("rrg", "fixed")
_METHODS = ("improved", "paper")


@dataclasses.dataclass(frozen=True)
class Params:
    """Every parameter of the chain; hashable, so a Params is a cache key.

    Attributes
    ----------
    star_fields : tuple of str
        Star fields combined into the PSF model (the paper: M4 + NGC 6572).
        If the default names are not in the data set, all its star fields are
        used.
    omega_star : float
        Star weight width omega_*, pixels (paper: 2).
    weight_rule : {"rrg", "fixed"}
        Galaxy weight width: "rrg" ``omega = max(omega_min, sqrt(A / pi))``
        from the catalogue's detection area A (section "w_choice"); "fixed"
        ``omega = omega_fixed``.
    omega_min, omega_fixed : float
        Pixels.
    fit_order : int
        Order of the PSF polynomial per chip (paper: 5).
    clip_sigma : float or None
        Sigma clipping of the PSF fit (None: no clipping).
    method : {"improved", "paper"}
        PSF inversion and 4th-order corrections (see :mod:`ksbcore.psf`).
    distortion : str
        Camera distortion solution of :func:`ksbcore.wfpc2.distortion_matrix`
        ("trauger", "cubic", "anderson_king", "idctab"), or "none" for data
        without camera distortion.
    small_range : (float, float)
        Small galaxies ``lo < d' < hi``, pixels (paper 1.0, 1.5).
    large_min : float
        Large galaxies ``d' > large_min``, pixels (tab:stats 1.5; the paper's
        profile figures 1.2).
    e_max : float
        Keep galaxies with ``|e| < e_max`` at each stage (paper 1).
    radial_bins : int
        Bins of the rotated-ellipticity profiles out to the chip corner.
    chips : tuple of int
        Chips used for the PSF model, the statistics and the shear (WF 2, 3, 4).
    star_snr_min : float
        Stars with weighted-flux S/N below this are rejected as faint.
    star_min_separation : float
        Stars with a catalogue neighbour closer than this are rejected, pixels.
    star_max_contamination : float
        Stars whose catalogue neighbours, farther than that, still add more
        than this to their ellipticity (the estimate of
        :func:`neighbour_contamination`) are rejected.
    saturation_fraction : float
        Stars whose peak pixel exceeds this fraction of the image's saturation
        level (header SATURATE/SATLEVEL/ATODSAT) are rejected.
    shear_sample : {"large", "small", "all"}
        Galaxies used for ``shear.ecsv`` (final stage d,a,i, ``|e| < e_max``).
    """

    star_fields: tuple = ("M4", "NGC6572")
    omega_star: float = 2.0
    weight_rule: str = "rrg"
    omega_min: float = 2.0
    omega_fixed: float = 2.0
    fit_order: int = 5
    clip_sigma: float | None = 3.0
    method: str = "improved"
    distortion: str = "trauger"
    small_range: tuple = (1.0, 1.5)
    large_min: float = 1.5
    e_max: float = 1.0
    radial_bins: int = 8
    chips: tuple = (2, 3, 4)
    star_snr_min: float = 30.0
    star_min_separation: float = 5.0
    star_max_contamination: float = 0.003
    saturation_fraction: float = 0.9
    shear_sample: str = "large"

    def __post_init__(self):
        # lists (e.g. from a widget) become tuples so that Params stays hashable
        for name in ("star_fields", "small_range", "chips"):
            value = getattr(self, name)
            if isinstance(value, str):
                value = (value,)
            object.__setattr__(self, name, tuple(value))
        object.__setattr__(self, "chips", tuple(int(c) for c in self.chips))
        problems = []
        if self.weight_rule not in _WEIGHT_RULES:
            problems.append(f"weight_rule={self.weight_rule!r} (expected one of {', '.join(_WEIGHT_RULES)})")
        if self.method not in _METHODS:
            problems.append(f"method={self.method!r} (expected one of {', '.join(_METHODS)})")
        if self.shear_sample not in ("large", "small", "all"):
            problems.append(f"shear_sample={self.shear_sample!r} (expected large, small or all)")
        for name in ("omega_star", "omega_min", "omega_fixed"):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                problems.append(f"{name}={getattr(self, name)!r} (must be a positive number of pixels)")
        if int(self.fit_order) != self.fit_order or self.fit_order < 0:
            problems.append(f"fit_order={self.fit_order!r} (must be an integer >= 0)")
        if len(self.small_range) != 2 or not self.small_range[0] < self.small_range[1]:
            problems.append(f"small_range={self.small_range!r} (must be (lo, hi) with lo < hi)")
        if int(self.radial_bins) != self.radial_bins or self.radial_bins < 1:
            problems.append(f"radial_bins={self.radial_bins!r} (must be an integer >= 1)")
        if not self.star_max_contamination > 0:
            problems.append(f"star_max_contamination={self.star_max_contamination!r} (must be a positive "
                            "ellipticity; use inf to keep every star)")
        if problems:
            raise DataError("Params: " + "; ".join(problems))

    # cache keys: the parameters each stage depends on
    def star_key(self):
        return (float(self.omega_star),)

    def selection_key(self):
        return (float(self.star_snr_min), float(self.star_min_separation), float(self.star_max_contamination),
                float(self.saturation_fraction))

    def psf_star_key(self):
        return (self.star_key(), self.method, self.distortion, self.selection_key())

    def psf_key(self, star_fields):
        return (tuple(star_fields), self.psf_star_key(), int(self.fit_order),
                None if self.clip_sigma is None else float(self.clip_sigma), self.chips)

    def weight_key(self):
        if self.weight_rule == "rrg":
            return ("rrg", float(self.omega_min))
        return ("fixed", float(self.omega_fixed))


@dataclasses.dataclass(frozen=True)
class Result:
    """Everything one run of the chain produces (tables are read-only).

    Attributes
    ----------
    params : Params
        The parameters used, with ``star_fields`` resolved to the fields
        actually combined (see :attr:`Params.star_fields`).
    distortion : Table
        Camera distortion ellipticity ``e^phi = 2 gamma`` (eq:epsilon_phi) on a
        grid: ``chip, x, y, e1, e2, e1r, e2r``.
    stars : dict of str -> Table
        Star field -> stars: ``chip, x, y, mag, flags, selected, snr``, raw
        (weighted, observed) ``e1, e2, e1r, e2r``, and ``e1_da, e2_da,
        e1r_da, e2r_da`` corrected for camera distortion and PSF anisotropy
        with the fitted PSF model, exactly as the galaxies.
    psf_grid : Table
        The fitted PSF (unweighted, camera-corrected, eq:pij_decomp) on a grid:
        ``chip, x, y, g, e1, e2, e1r, e2r, flags``.
    model_psf : dict of str -> Table
        Focus label (e.g. "-1.5um") -> model-PSF stars: ``chip, x, y, e1, e2,
        e1r, e2r, flags`` (weighted with omega_*, as observed).
    galaxies : Table
        Every galaxy of every pointing at every stage (see
        :meth:`Pipeline.galaxies`).
    stats : Table
        tab:stats (:func:`ksbcore.diagnostics.stats_table`).
    shear : Table
        One row per pointing and chip: ``pointing, chip, n, G, gamma1, gamma2,
        gamma1_err, gamma2_err`` (+ ``gamma1_true, gamma2_true`` with a truth).
    profiles : dict of (str, str) -> Table
        (sample, corrections) as in ``stats`` -> :func:`radial_profile` table,
        plus ("small galaxies", "model") and ("large galaxies", "model"): the
        eq:comb prediction.
    meta : dict
        Data set name, whether it is simulated, the star fields used.
    psf_model : object
        The fitted :class:`ksbcore.psffield.PSFFieldModel`.
    """

    params: Params
    distortion: Table
    stars: dict
    psf_grid: Table
    model_psf: dict
    galaxies: Table
    stats: Table
    shear: Table
    profiles: dict = dataclasses.field(default_factory=dict)
    meta: dict = dataclasses.field(default_factory=dict)
    psf_model: object = None

    def combined_stars(self):
        """The stars of the fields combined into the PSF model, one table."""
        names = [n for n in self.meta.get("star_fields", ()) if n in self.stars]
        return vstack([self.stars[n] for n in names], metadata_conflicts="silent")


# --- helpers ------------------------------------------------------------------------

def sample_data_path():
    """The shipped sample data: ``<repository>/sample_data``."""
    return Path(__file__).resolve().parent.parent / "sample_data"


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


def _chip_rows(catalogue, images, name):
    chips = np.asarray(catalogue["chip"], int)
    unknown = sorted(set(np.unique(chips).tolist()) - set(images))
    if unknown:
        raise DataError(f"{name}: catalogue chip(s) {unknown} not in the image (has {sorted(images)})")
    return {c: np.flatnonzero(chips == c) for c in images if np.any(chips == c)}


def _measure_field(images, catalogue, omega, name="catalogue"):
    """Moments of every catalogue object on its chip, in catalogue order, after
    subtracting each chip's sky, with pixel-noise errors from its robust noise
    estimate (:func:`sky_and_noise`; columns ``sky``, ``noise``)."""
    from .moments import measure_moments

    arrays = _image_arrays(images)
    omega = np.broadcast_to(np.asarray(omega, float), (len(catalogue),))
    pieces, order = [], []
    for chip, rows in _chip_rows(catalogue, arrays, name).items():
        sky, sigma = sky_and_noise(arrays[chip])
        image = arrays[chip] - sky
        table = measure_moments(image, np.asarray(catalogue["x"], float)[rows],
                                np.asarray(catalogue["y"], float)[rows], omega[rows], variance=sigma**2)
        table["chip"] = np.full(rows.size, chip)
        table["sky"] = np.full(rows.size, sky)
        table["noise"] = np.full(rows.size, sigma)
        pieces.append(table)
        order.append(rows)
    if not pieces:
        raise DataError(f"{name}: no objects on any chip")
    out = vstack(pieces, metadata_conflicts="silent")
    out = out[np.argsort(np.concatenate(order), kind="stable")]
    for col in ("id", "mag", "area", "kind"):
        if col in catalogue.colnames:
            out[col] = catalogue[col]
    return out


def _positions(table):
    """Measured centroid, or the input position where there is none."""
    x, y = np.asarray(table["x"], float), np.asarray(table["y"], float)
    if "x_input" in table.colnames:
        x = np.where(np.isfinite(x), x, np.asarray(table["x_input"], float))
        y = np.where(np.isfinite(y), y, np.asarray(table["y_input"], float))
    return x, y


def _phi(chip, x, y, distortion):
    """Camera distortion matrix (eq:phi_def) at the objects, or None for
    "none"; NaN-free: objects without a position get phi = 0 (they are flagged)."""
    if distortion == DISTORTION_NONE:
        return None
    from .wfpc2 import distortion_matrix

    phi = distortion_matrix(np.asarray(chip, int), x, y, solution=distortion)
    return np.where(np.isfinite(phi), phi, 0.0)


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


def _with_rotated(table, suffix=""):
    e1r, e2r = dg.rotate_ellipticity(table["e1" + suffix], table["e2" + suffix],
                                     *_positions(table)) if len(table) else (np.zeros(0), np.zeros(0))
    table["e1r" + suffix], table["e2r" + suffix] = e1r, e2r
    return table


# --- per-pointing work (pure) ----------------------------------------------------------

def galaxy_omega(catalogue, params):
    """Galaxy weight widths of the weight rule (pixels): ``max(omega_min,
    sqrt(A/pi))`` (section "w_choice") or ``omega_fixed``."""
    if params.weight_rule == "fixed":
        return np.full(len(catalogue), float(params.omega_fixed))
    area = catalogue["area"] if "area" in catalogue.colnames else np.full(len(catalogue), np.nan)
    return dg.weight_rule_rrg(area, params.omega_min)


def measure_pointing(images, catalogue, params):
    """Measured moments of one pointing's galaxies (pure).

    Parameters
    ----------
    images : dict of int -> ChipImage or 2-D array
    catalogue : Table
        ``x, y`` (0-based pixels), ``chip``, optional ``area`` (pixels^2),
        ``id``, ``mag``.
    params : Params
        Only the weight-rule parameters are used.

    Returns
    -------
    Table
        :func:`ksbcore.moments.measure_moments` columns plus ``chip``,
        ``noise`` (pixel rms), ``dprime = sqrt(d2)`` (pixels), in catalogue order.
    """
    table = _measure_field(images, catalogue, galaxy_omega(catalogue, params), "galaxy catalogue")
    with np.errstate(invalid="ignore"):  # NaN for a non-positive d2 (flagged)
        table["dprime"] = np.sqrt(np.asarray(table["d2"], float))
    return table


def _psf_at(psf_model, chip, x, y):
    """The PSF model at the objects, a ``psf_moments``-like table; rows the
    model cannot evaluate carry ``PSF_INVALID``."""
    psf = psf_model.evaluate(np.asarray(chip, int), x, y)
    if "flags" not in psf.colnames:
        psf["flags"] = np.zeros(len(psf), np.int64)
    bad = ~np.isfinite(np.asarray(psf["p11"], float))
    psf["flags"] = np.asarray(psf["flags"], np.int64) | np.where(bad, F.PSF_INVALID, 0)
    return psf


def _stage_tables(moments, psf, phi, method, stages):
    """Corrected tables after each stage, keyed "d", "d,a", "d,a,i"
    (:func:`ksbcore.correct.correct_stages`)."""
    from .correct import correct_stages

    tables = correct_stages(moments, psf, phi=phi, stages=stages, method=method)
    return {",".join(code): table for code, table in tables.items() if code != "raw"}


def correct_pointing(moments, psf_model, params, stages="dai"):
    """Correct measured moments for camera distortion, PSF anisotropy and
    isotropic PSF, keeping every stage (pure).

    Parameters
    ----------
    moments : Table
        :func:`measure_pointing` output (or any ``measure_moments`` table with
        ``chip``).
    psf_model : PSFFieldModel
        Fitted PSF model (:meth:`Pipeline.psf_model`).
    params : Params
        ``distortion`` and ``method`` are used.
    stages : str
        "dai" (galaxies) or "da" (stars corrected as galaxies).

    Returns
    -------
    Table
        One row per object, in order: ``chip, x, y, omega, flux, d2, dprime``,
        raw ``e1, e2``; per stage ``e1_d, e2_d``, ``e1_da, e2_da``,
        ``e1_dai, e2_dai``, each with ``e1r*, e2r*``; ``omega_g`` and the
        final stage's ``d2_final, lam_final, mu1_final, mu2_final, nu1_final,
        nu2_final`` (for the shear susceptibility, eq:epsilon_gamma); the PSF
        model at the object ``psf_g, psf_e1, psf_e2`` (unweighted,
        eq:pij_decomp); camera ``ephi1, ephi2`` (eq:epsilon_phi); the eq:comb
        prediction ``e1_comb, e2_comb`` for the object's d' with ``e* = e^p +
        e^phi``; ``flags`` (measurement | PSF | correction bits).
    """
    x, y = _positions(moments)
    chip = np.asarray(moments["chip"], int)
    psf = _psf_at(psf_model, chip, x, y)
    phi = _phi(chip, x, y, params.distortion)
    corrected = _stage_tables(moments, psf, phi, params.method, stages)
    if phi is None:
        phi = np.zeros((len(x), 2, 2))
    out = Table()
    for col in ("id", "chip", "x", "y", "x_input", "y_input", "omega", "flux", "flux_err", "mag", "area",
                "d2", "dprime", "sky", "noise", "e1", "e2", "e1_err", "e2_err"):
        if col in moments.colnames:
            out[col] = moments[col]
    if "dprime" not in out.colnames:
        out["dprime"] = np.sqrt(np.asarray(moments["d2"], float))
    flags = np.asarray(moments["flags"], np.int64) | np.asarray(psf["flags"], np.int64)
    last = None
    for label, table in corrected.items():
        suffix = STAGES[label]
        out["e1" + suffix] = table["e1"]
        out["e2" + suffix] = table["e2"]
        flags = flags | np.asarray(table["flags"], np.int64)
        last = table
    if last is not None:
        for col in ("omega_g", "d2", "lam", "mu1", "mu2", "nu1", "nu2"):
            if col in last.colnames:
                out[col if col == "omega_g" else f"{col}_final"] = last[col]
    out["psf_g"], out["psf_e1"], out["psf_e2"] = psf["g"], psf["e1"], psf["e2"]
    ephi1 = phi[:, 0, 0] - phi[:, 1, 1]
    ephi2 = phi[:, 0, 1] + phi[:, 1, 0]
    out["ephi1"], out["ephi2"] = ephi1, ephi2
    # eq:comb with e* = e^p + e^phi (the star's observed ellipticity, section comb)
    g = np.asarray(psf["g"], float)
    dprime = np.asarray(out["dprime"], float)
    e_star1, e_star2 = np.asarray(psf["e1"], float) + ephi1, np.asarray(psf["e2"], float) + ephi2
    out["e1_comb"] = dg.comb_model(dprime, g, e_star1, 0.5 * ephi1)
    out["e2_comb"] = dg.comb_model(dprime, g, e_star2, 0.5 * ephi2)
    out["flags"] = flags
    for suffix in [""] + [STAGES[label] for label in corrected]:
        _with_rotated(out, suffix)
    return out


def process_pointing(images, catalogue, psf_model, params):
    """One pointing from images and catalogue to the corrected catalogue
    (every stage): :func:`measure_pointing` then :func:`correct_pointing`.
    A pure function of its arguments (map it over pointings as you like)."""
    return correct_pointing(measure_pointing(images, catalogue, params), psf_model, params)


# --- the pipeline -----------------------------------------------------------------------

class Pipeline:
    """The whole chain on one data set, with every intermediate cached.

    Parameters
    ----------
    data : str, Path, Dataset or None
        A data-set directory (with ``dataset.toml``), a loaded
        :class:`ksbcore.io.Dataset`, or None for the shipped sample data.

    Raises
    ------
    DataError
        No sample data shipped (None given), or a bad data set.
    """

    def __init__(self, data=None):
        if data is None:
            path = sample_data_path()
            if not (path / "dataset.toml").is_file():
                raise DataError(f"{path}: the sample data are not there (regenerate them with "
                                "`ksbcore simulate`, or give a data directory)")
            data = path
        self.dataset = data if isinstance(data, Dataset) else load_dataset(data)
        self._cache = collections.OrderedDict()
        self._lock = threading.RLock()
        #: how many times each expensive step ran (for tests and profiling)
        self.calls = {"measure_stars": 0, "measure_galaxies": 0, "fit_psf": 0, "correct": 0}

    # -- cache plumbing
    def _cached(self, kind, key, make):
        full = (kind, key)
        with self._lock:  # one computation per key, even with several dashboard sessions
            if full in self._cache:
                self._cache.move_to_end(full)
                return self._cache[full]
            value = self._cache[full] = make()
            # least recently used entries of this kind go first (bounded memory)
            same = [k for k in self._cache if k[0] == kind]
            for old in same[:max(0, len(same) - CACHE_PER_KIND)]:
                del self._cache[old]
            return value

    def _field_inputs(self, name):
        def read():
            spec = self.dataset.field(name)
            # positions off the chip are flagged OFF_IMAGE per object, not an error
            return spec.read_images(), spec.read_catalogue()
        return self._cached("inputs", name, read)

    # -- stars
    def star_fields(self, params=Params()):
        """The star fields the PSF model combines (see :attr:`Params.star_fields`)."""
        available = [f.name for f in self.dataset.of_kind("stars")]
        wanted = list(params.star_fields)
        missing = [n for n in wanted if n not in available]
        if not missing and wanted:
            return tuple(wanted)
        if tuple(wanted) in (Params().star_fields, ()) and available:
            return tuple(available)
        raise DataError(f"{self.dataset.path}: star field(s) {', '.join(missing) or '(none)'} not in the data set "
                        f"(has {', '.join(available) or 'no star fields'})")

    def star_moments(self, field, omega_star):
        """Moments of a star (or model-PSF) field's stars at weight ``omega_star``
        (pixels), in catalogue order; cached on (field, omega_star)."""
        def make():
            images, catalogue = self._field_inputs(field)
            self.calls["measure_stars"] += 1
            return _measure_field(images, catalogue, float(omega_star), field)
        return self._cached("star_moments", (field, float(omega_star)), make)

    def _psf_stars_field(self, field, params):
        def make():
            from .psf import correct_psf_distortion, psf_moments

            stars = self.star_moments(field, params.omega_star)
            images, catalogue = self._field_inputs(field)
            psf = psf_moments(stars, params.omega_star, method=params.method)
            x, y = _positions(stars)
            phi = _phi(stars["chip"], x, y, params.distortion)
            if phi is not None:
                psf = correct_psf_distortion(psf, phi)
            flags, snr = select_stars(stars, catalogue, images, params, self.dataset.field(field).meta)
            psf["flags"] = np.asarray(psf["flags"], np.int64) | flags
            psf["snr"] = snr
            psf["field"] = np.full(len(psf), field)
            psf["chip"] = stars["chip"]
            psf["x"], psf["y"] = x, y
            psf["selected"] = (np.asarray(psf["flags"]) == 0) & np.isin(psf["chip"], params.chips)
            return psf
        return self._cached("psf_stars", (field, params.psf_star_key()), make)

    def psf_stars(self, params=Params()):
        """PSF moments of the stars of every field combined into the model:
        :func:`ksbcore.psf.psf_moments` at ``omega_star``, corrected for the
        camera distortion (:func:`ksbcore.psf.correct_psf_distortion`), with
        the selection flags (:func:`select_stars`) and columns ``field, snr,
        selected``."""
        fields = self.star_fields(params)
        return vstack([self._psf_stars_field(f, params) for f in fields], metadata_conflicts="silent")

    def psf_model(self, params=Params()):
        """The PSF model fitted to the selected stars (a polynomial of
        ``fit_order`` per chip and moment component); cached on star fields,
        omega_star, fit_order, clip_sigma, method, distortion, selection."""
        fields = self.star_fields(params)

        def make():
            from .psffield import PSFFieldModel

            stars = self.psf_stars(params)
            # rejected stars stay in the fit input (flagged), so the model's
            # residual tables show them; chips without stars are not fitted
            stars["flags"] = np.where(stars["selected"], stars["flags"], stars["flags"] | F.STAR_REJECTED)
            chips = [c for c in params.chips if np.any(np.asarray(stars["chip"]) == c)]
            if not chips:
                raise DataError(f"{self.dataset.path}: no stars on chips {list(params.chips)} in "
                                f"{', '.join(fields)}")
            self.calls["fit_psf"] += 1
            return PSFFieldModel.fit(stars, order=int(params.fit_order), clip_sigma=params.clip_sigma, chips=chips)
        return self._cached("psf_model", params.psf_key(fields), make)

    # -- galaxies
    def galaxy_moments(self, params=Params()):
        """Measured moments of every galaxy of every pointing, with ``pointing``
        and ``field`` columns; cached on the weight-rule parameters only."""
        def make():
            pieces = []
            for spec in self.dataset.of_kind("galaxies"):
                images, catalogue = spec.read_images(), spec.read_catalogue()
                self.calls["measure_galaxies"] += 1
                table = measure_pointing(images, catalogue, params)
                table["pointing"] = np.full(len(table), str(spec.meta.get("pointing", spec.name)))
                table["field"] = np.full(len(table), spec.name)
                pieces.append(table)
            if not pieces:
                raise DataError(f"{self.dataset.path}: no galaxy fields in the data set")
            return vstack(pieces, metadata_conflicts="silent")
        return self._cached("galaxy_moments", params.weight_key(), make)

    def _corrected(self, params):
        fields = self.star_fields(params)

        def make():
            moments = self.galaxy_moments(params)
            self.calls["correct"] += 1
            table = correct_pointing(moments, self.psf_model(params), params)
            table.add_column(moments["pointing"], name="pointing", index=0)
            table.add_column(moments["field"], name="field", index=1)
            return table
        return self._cached("corrected", (params.weight_key(), params.psf_key(fields)), make)

    def galaxies(self, params=Params()):
        """Every galaxy at every stage, with the subsamples of ``params``.

        Columns: ``pointing, field, id, chip, x, y, omega, flux, mag, area, d2,
        dprime`` (observed d' = sqrt(d2) of the raw moments, pixels), raw
        ``e1, e2`` and ``e1_d, e2_d``, ``e1_da, e2_da``, ``e1_dai, e2_dai``,
        each with its ``e1r*, e2r*``; ``omega_g``; the final stage's spinors
        ``lam_final ... nu2_final``; ``psf_g, psf_e1, psf_e2`` (PSF model at
        the galaxy); ``ephi1, ephi2`` (camera distortion ellipticity);
        ``e1_comb, e2_comb`` (eq:comb); ``flags``; and the boolean size
        subsamples ``small`` (``lo < d' < hi``) and ``large`` (``d' >
        large_min``) of good measurements (no :data:`ksbcore.flags.BAD_MOMENTS`
        bit).  The ``|e| < e_max`` cut depends on the stage and is applied
        where the stage is used (stats, profiles, shear).  A fresh table each
        call (the cached correction is not touched).
        """
        table = self._corrected(params).copy(copy_data=False)
        good = (np.asarray(table["flags"]) & F.BAD_MOMENTS) == 0
        masks = dg.subsample_masks(table["dprime"], None, params.small_range, params.large_min, params.e_max)
        table["small"] = masks["small"] & good
        table["large"] = masks["large"] & good
        return table

    # -- the other tables of a Result
    def distortion_grid(self, params=Params()):
        """Camera distortion ellipticity (eq:epsilon_phi) on a grid of every
        chip in ``params.chips``: ``chip, x, y, e1, e2, e1r, e2r``."""
        def make():
            from .wfpc2 import chip_grid

            gx, gy = chip_grid(GRID_STEP)
            chip = np.repeat(params.chips, gx.size)
            x, y = np.tile(gx, len(params.chips)), np.tile(gy, len(params.chips))
            phi = _phi(chip, x, y, params.distortion)
            phi = np.zeros((len(x), 2, 2)) if phi is None else phi
            table = Table({"chip": chip, "x": x, "y": y, "e1": phi[:, 0, 0] - phi[:, 1, 1],
                           "e2": phi[:, 0, 1] + phi[:, 1, 0]})
            return _with_rotated(table)
        return self._cached("distortion", (params.distortion, params.chips), make)

    def psf_grid(self, params=Params()):
        """The fitted PSF on a grid: ``chip, x, y, g, e1, e2, e1r, e2r, flags``."""
        fields = self.star_fields(params)

        def make():
            from .wfpc2 import chip_grid

            gx, gy = chip_grid(GRID_STEP)
            chip = np.repeat(params.chips, gx.size)
            x, y = np.tile(gx, len(params.chips)), np.tile(gy, len(params.chips))
            psf = _psf_at(self.psf_model(params), chip, x, y)
            table = Table({"chip": chip, "x": x, "y": y, "g": psf["g"], "e1": psf["e1"], "e2": psf["e2"],
                           "flags": psf["flags"]})
            return _with_rotated(table)
        return self._cached("psf_grid", params.psf_key(fields), make)

    def stars(self, params=Params()):
        """Star field -> star table of :attr:`Result.stars` (raw and
        self-corrected with the PSF model, stages d, a)."""
        fields = self.star_fields(params)

        def make():
            model = self.psf_model(params)
            out = {}
            for spec in self.dataset.of_kind("stars"):
                moments = self.star_moments(spec.name, params.omega_star)
                psf_stars = self._psf_stars_field(spec.name, params)
                table = correct_pointing(moments, model, params, stages="da")
                table["flags"] = np.asarray(table["flags"], np.int64) | np.asarray(psf_stars["flags"], np.int64)
                table["selected"] = psf_stars["selected"]
                table["snr"] = psf_stars["snr"]
                out[spec.name] = table
            return out
        return self._cached("stars", params.psf_key(fields), make)

    def model_psf(self, params=Params()):
        """Focus label -> model-PSF stars measured at ``omega_star`` (raw)."""
        def make():
            out = {}
            for spec in self.dataset.of_kind("model_psf"):
                focus = spec.meta.get("focus_um")
                label = f"{float(focus):+.1f}um" if focus is not None else spec.name
                m = self.star_moments(spec.name, params.omega_star)
                table = Table({"chip": m["chip"], "x": m["x"], "y": m["y"], "e1": m["e1"], "e2": m["e2"],
                               "flags": m["flags"]})
                out[label] = _with_rotated(table)
            return out
        return self._cached("model_psf", params.star_key(), make)

    def shear_table(self, galaxies, params=Params()):
        """``shear.ecsv``: the shear of each pointing and chip from the
        ``shear_sample`` galaxies at the last stage (d,a,i) with ``|e| <
        e_max`` (eq:gamma_epsilon, :func:`ksbcore.shear.shear`).  With a
        truth table, ``gamma1_true, gamma2_true`` and, in ``meta``, the fit
        of :func:`ksbcore.shear.compare_to_truth` as ``truth_fit`` (or why
        there is none as ``truth_fit_error``)."""
        from .shear import compare_to_truth, shear

        with np.errstate(invalid="ignore"):
            keep = np.hypot(galaxies["e1_dai"], galaxies["e2_dai"]) < params.e_max
        keep &= (np.asarray(galaxies["flags"]) & F.BAD_MOMENTS) == 0
        if params.shear_sample != "all":
            keep &= np.asarray(galaxies[params.shear_sample], bool)
        keep &= np.isin(galaxies["chip"], params.chips)
        sub = galaxies[keep]
        final = Table({"e1": sub["e1_dai"], "e2": sub["e2_dai"], "lam": sub["lam_final"],
                       "mu1": sub["mu1_final"], "mu2": sub["mu2_final"], "nu1": sub["nu1_final"],
                       "nu2": sub["nu2_final"], "omega_g": sub["omega_g"], "d2": sub["d2_final"],
                       "flags": np.zeros(len(sub), np.int64)})
        rows = []
        pointing = np.asarray(sub["pointing"]).astype(str)
        chip = np.asarray(sub["chip"], int)
        for p in sorted(set(np.asarray(galaxies["pointing"]).astype(str))):
            for c in params.chips:
                sel = (pointing == p) & (chip == c)
                s = shear(final[sel]) if sel.any() else {"n": 0}
                rows.append((p, c, int(s["n"]), *(float(s.get(k, np.nan)) for k in
                             ("G", "gamma1", "gamma2", "gamma1_err", "gamma2_err"))))
        table = Table(rows=rows or None, names=("pointing", "chip", "n", "G", "gamma1", "gamma2", "gamma1_err",
                                                "gamma2_err"), dtype=(str, int, int, float, float, float, float,
                                                                      float))
        truth = self.dataset.read_truth()
        if truth is not None:
            lookup = {(str(t["pointing"]), int(t["chip"])): (float(t["gamma1_true"]), float(t["gamma2_true"]))
                      for t in truth}
            values = np.array([lookup.get((str(r["pointing"]), int(r["chip"])), (np.nan, np.nan)) for r in table])
            table["gamma1_true"] = values[:, 0] if len(table) else np.zeros(0)
            table["gamma2_true"] = values[:, 1] if len(table) else np.zeros(0)
            try:
                table.meta["truth_fit"] = compare_to_truth(table)
            except DataError as exc:
                table.meta["truth_fit_error"] = str(exc)
        table.meta["sample"] = f"{params.shear_sample} galaxies, stage d,a,i, |e| < {params.e_max}"
        return table

    def profiles(self, result_pieces, params=Params()):
        """Radial profiles of every tab:stats sample and stage (and eq:comb)."""
        distortion, stars, model_psf, galaxies, fields = result_pieces
        rmax = dg.CHIP_CORNER_RADIUS
        bins = int(params.radial_bins)
        chips = np.asarray(params.chips)

        def profile(table, suffix, mask=None):
            use = np.isin(np.asarray(table["chip"]), chips)
            if mask is not None:
                use &= mask
            x, y = _positions(table)
            return dg.radial_profile(x[use], y[use], np.asarray(table["e1" + suffix])[use],
                                     np.asarray(table["e2" + suffix])[use], bins, rmax)

        out = {("camera distortion", ""): profile(distortion, "")}
        star_tables = dict(stars)
        if len(fields) > 1:
            star_tables = {"+".join(fields): vstack([stars[f] for f in fields], metadata_conflicts="silent"),
                           **star_tables}
        for name, table in star_tables.items():
            good = np.asarray(table["selected"], bool)
            out[(f"stars {name}", "")] = profile(table, "", good)
            out[(f"stars {name}", "d,a")] = profile(table, "_da", good)
        for label, table in model_psf.items():
            out[(f"model PSF {label}", "")] = profile(table, "", np.asarray(table["flags"]) == 0)
        for sample, stages in (("small", ("", "d", "d,a")), ("large", ("", "d", "d,a", "d,a,i"))):
            base = np.asarray(galaxies[sample], bool)
            for stage in stages:
                suffix = STAGES[stage]
                with np.errstate(invalid="ignore"):
                    keep = base & (np.hypot(galaxies["e1" + suffix], galaxies["e2" + suffix]) < params.e_max)
                out[(f"{sample} galaxies", stage)] = profile(galaxies, suffix, keep)
            with np.errstate(invalid="ignore"):
                keep = base & (np.hypot(galaxies["e1"], galaxies["e2"]) < params.e_max)
            out[(f"{sample} galaxies", "model")] = profile(galaxies, "_comb", keep)
        return out

    def run(self, params=Params()):
        """The whole chain for ``params``: a :class:`Result` (cached on params)."""
        def make():
            fields = self.star_fields(params)
            distortion = self.distortion_grid(params)
            stars = self.stars(params)
            model_psf = self.model_psf(params)
            galaxies = self.galaxies(params)
            stats = dg.stats_table(distortion, stars, model_psf, galaxies, star_fields=fields,
                                   chips=params.chips, e_max=params.e_max)
            profiles = self.profiles((distortion, stars, model_psf, galaxies, fields), params)
            meta = {"dataset": self.dataset.name, "simulated": self.dataset.simulated,
                    "description": self.dataset.description, "star_fields": fields}
            # the Result says which star fields were used (the default names
            # fall back to the data set's own star fields)
            used = dataclasses.replace(params, star_fields=fields)
            return Result(params=used, distortion=distortion, stars=stars, psf_grid=self.psf_grid(params),
                          model_psf=model_psf, galaxies=galaxies, stats=stats,
                          shear=self.shear_table(galaxies, params), profiles=profiles, meta=meta,
                          psf_model=self.psf_model(params))
        return self._cached("run", params, make)

    def clear_cache(self):
        """Forget every cached intermediate (e.g. after the files changed)."""
        self._cache.clear()


def _plain_meta(params, result, fits=False):
    """Provenance for the written tables: the data set and every parameter
    (as one JSON card in FITS files, whose keywords are 8 characters)."""
    values = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(params).items()}
    meta = {"dataset": result.meta.get("dataset", ""), "simulated": bool(result.meta.get("simulated", False))}
    if fits:
        return {"DATASET": meta["dataset"], "SIMULATD": meta["simulated"], "PARAMS": json.dumps(values)}
    meta["params"] = values
    return meta


def run_to_directory(data, out, params=Params(), progress=None):
    """Run the chain on a data set and write its products (``ksbcore run``).

    Writes to ``out``: ``galaxies.fits`` (every galaxy, every stage),
    ``stars.fits`` (the star fields, raw and self-corrected, with the
    selection), ``psf_model.ecsv`` (the fitted PSF on a grid per chip),
    ``psf_coefficients.ecsv`` (the fit's coefficients, when the model provides
    them), ``stats.ecsv`` (tab:stats), ``shear.ecsv`` and
    ``shear_catalogue.fits`` (per-galaxy shear, :mod:`ksbcore.archival.lensing`).

    Parameters
    ----------
    data : str, Path, Dataset or None
        Data set (None: the shipped sample data).
    out : str or Path
        Output directory (created).
    params : Params
    progress : callable, optional
        Called with a one-line message before each step.

    Returns
    -------
    Result
    """
    say = progress or (lambda message: None)
    say("reading the data set")
    pipe = Pipeline(data)
    if pipe.dataset.simulated:
        say(f"data set {pipe.dataset.name!r} is simulated (not archival HST data)")
    say("measuring stars and fitting the PSF model")
    pipe.psf_model(params)
    say("measuring galaxies")
    pipe.galaxy_moments(params)
    say("correcting galaxies and computing statistics")
    result = pipe.run(params)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meta, fits_meta = _plain_meta(params, result), _plain_meta(params, result, fits=True)
    say(f"writing results to {out}")
    galaxies = result.galaxies.copy()
    galaxies.meta = dict(fits_meta)
    write_table(galaxies, out / "galaxies.fits")
    stars = vstack([t for t in result.stars.values()], metadata_conflicts="silent") if result.stars else Table()
    if result.stars:
        stars.add_column(np.concatenate([np.full(len(t), n) for n, t in result.stars.items()]), name="field",
                         index=0)
    stars.meta = dict(fits_meta)
    write_table(stars, out / "stars.fits")
    grid = result.psf_grid.copy()
    grid.meta = dict(meta)
    write_table(grid, out / "psf_model.ecsv")
    to_table = getattr(result.psf_model, "to_table", None)
    if callable(to_table):
        write_table(to_table(), out / "psf_coefficients.ecsv")
    for name, table in (("stats.ecsv", result.stats), ("shear.ecsv", result.shear)):
        table = table.copy()
        table.meta.update(meta)
        write_table(table, out / name)
    write_shear_catalogue(result, pipe.dataset, out, params)
    return result
