"""Simulated WFPC2 fields and the shipped sample data set.

Three kinds of fields, in the manifest format of :mod:`ksbcore.io`:

Model-PSF grids (``kind = "model_psf"``, the Tiny Tim role, fig:tt)
    Noiseless PSF stamps of :mod:`.optics`' Tiny Tim model on a 12 x 12
    grid per chip, at focus -1.5, +2.0 and -5.0 um, each drawn directly
    (no interpolation) with the camera distortion applied, at evenly spread
    sub-pixel phases (:func:`phased_grid`).

Star fields (``kind = "stars"``, M4 and NGC 6572, section "Globular Clusters")
    About 330 stars per chip over a wide range of magnitudes: some saturate
    (clipped at the ADC level), some are too faint, some are close pairs, so
    that a selection like the paper's keeps about 160 per chip.  Each field
    has its own :class:`~.optics.PSFState` (focus and a radial astigmatism
    the model lacks), chosen so that the raw star moments at omega* = 2 give
    the paper's mean rotated ellipticities (-0.040 and -0.053; the numbers
    measured on the shipped data are in ``sample_data/README.md``).

Galaxy field (``kind = "galaxies"``, the Survey Strip, section "Survey Strip")
    Pointings of the three WF chips, each chip with its own known input
    shear; bulge + disk galaxies down to I ~ 27.5 with sky-limited noise
    (F814W, 2800 s), detected with ``sep`` into a catalogue of 0-based
    positions and detection areas ``area`` (pixels^2) cut at I < 26, and a
    truth catalogue matched to it.

Every image has the camera distortion of :mod:`ksbcore.wfpc2` (the
default "trauger" solution at 800 nm), the pixel response, charge diffusion,
Poisson and read noise, and is stored in DN with the known sky level
subtracted.  Randomness comes only from numpy Generators seeded by
``SeedSequence(seed, spawn_key=(kind, index, chip))``, so every chip is
reproducible on its own and the same seed gives identical files (the first
``n`` pointings of a longer strip are the same as a strip of ``n``).

:func:`ksbcore.simulate.make_sample_data` writes them all; ``ksbcore
simulate`` calls it.
"""

import dataclasses

import galsim
import numpy as np
import sep
from astropy.table import Table

from .. import wfpc2
from .optics import DEFAULT_WAVELENGTH_NM, PSFState
from .render import CHIP_SHAPE, DetectorModel, PSFGrid, add_noise, render_chip

__all__ = [
    "DEFAULT_SEED", "MODEL_FOCUS_UM", "MODEL_STATES", "STAR_FIELDS", "STRIP_STATE", "STRIP_DETECTOR",
    "SimConfig", "model_grid_chip", "star_field_chip", "galaxy_chip",
    "detect_sources", "match_detections", "ExactPSF", "phased_grid", "model_grid_positions",
]

#: Seed of the shipped sample data.
DEFAULT_SEED = 20000101
#: Focus values of the model-PSF grids, microns (table tab:stats, fig:inst).
MODEL_FOCUS_UM = (-1.5, 2.0, -5.0)
MODEL_STATES = {f: PSFState(f"model {f:+.1f}um", focus_um=f) for f in MODEL_FOCUS_UM}

#: The cluster fields: name -> (PSF state, detector).  The focus offsets
#: stand for orbital breathing about -1.5 um (fig:focus); the radial
#: astigmatism amplitudes (fitted with python -m ksbcore.simulate.tune_psf_states) make
#: the true PSFs' <e1r> -0.048 and -0.058, 0.006 and 0.016 more tangential
#: than the model grid's -0.042, as the paper's clusters (-0.040, -0.053) are
#: 0.005 and 0.018 beyond its Tiny Tim grid (-0.035).
STAR_FIELDS = {
    "M4": (PSFState("M4", focus_um=-1.3, radial_astig_waves=0.0040),
           DetectorModel(exptime_s=400.0, sky_dn_per_s=0.005)),
    "NGC6572": (PSFState("NGC6572", focus_um=-1.9, radial_astig_waves=0.0102),
                DetectorModel(exptime_s=400.0, sky_dn_per_s=0.005)),
}
#: PSF state of the Survey Strip pointings: the mean focus of fig:focus and
#: a radial astigmatism between the two clusters', so the combined-star PSF
#: model is close to, but not exactly, the galaxies' PSF.
STRIP_STATE = PSFState("Survey Strip", focus_um=-1.5, radial_astig_waves=0.0071)
#: Survey Strip F814W exposure: 2800 s, sky 22.0 mag/arcsec^2 in I
#: (0.0072 DN/s per WF pixel at the gain-7 zero point 21.66), so the sky is
#: 20 DN = 141 e- per pixel and the pixel noise 1.84 DN: an I = 26 galaxy
#: (51 DN) has S/N ~ 6 over ~20 pixels, the paper's detection limit.
STRIP_DETECTOR = DetectorModel(exptime_s=2800.0, sky_dn_per_s=0.0072)

_KIND_STARS, _KIND_GALAXIES, _KIND_SHEAR = 1, 2, 3


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Knobs of the simulated data set (defaults: the shipped sample data).

    Attributes
    ----------
    chips : tuple of int
        Chips simulated (the three WF chips).
    shape : (int, int)
        Chip image shape (ny, nx), pixels.
    model_grid : int
        Model-PSF positions per axis per chip.
    model_flux_dn : float
        Flux of each model-PSF stamp, DN.
    stars_per_chip : int
        Single stars per chip before the close companions are added.
    pair_fraction : float
        Fraction of stars given a catalogued companion 2-4.5 px away.
    star_mag_range : (float, float)
        Star magnitudes, uniform (F814W, zero point 21.66 at 1 DN/s).
    galaxies_per_chip : float
        Mean number of input galaxies per chip with ``galaxy_mag_range``.
    galaxy_mag_range : (float, float)
        Input galaxy magnitudes, counts ``dN/dm ~ 10^(count_slope m)``.
    count_slope : float
        Slope of the galaxy number counts, dex per magnitude.
    catalogue_mag_limit : float
        Detections brighter than this (sep Kron magnitude) are catalogued.
    size_at_i24_px : float
        Median disk half-light radius at I = 24, pixels.
    size_slope : float
        d log10(r_half) / d mag.
    size_scatter : float
        Log-normal scatter of the half-light radius (natural log).
    e_sigma : float
        Per-component dispersion of the intrinsic ellipticity (a distortion,
        :mod:`ksbcore.conventions`), before truncation at ``e_max``.
    e_max : float
        Largest intrinsic |e|.
    shear_rms : float
        Per-component rms of the input shear of each chip.
    detect_thresh : float
        sep threshold, in units of the background rms (on the filtered image).
    detect_minarea : int
        sep minimum area, pixels.
    psf_nodes : int
        PSF-grid nodes per axis (:class:`~.render.PSFGrid`).
    psf_truth_grid : int
        Positions per axis of ``truth/psf_truth.ecsv``.
    psf_truth_phases : int
        Sub-pixel phases per axis averaged in ``truth/psf_truth.ecsv``.
    distortion : bool
        Apply the camera distortion.
    fast_optics : bool
        Coarse pupil sampling for the optical PSFs (~10x faster, e within
        ~1e-3): for tests of the machinery only, never for shipped data.
    """

    chips: tuple = (2, 3, 4)
    shape: tuple = CHIP_SHAPE
    model_grid: int = 12
    model_flux_dn: float = 1.0e5
    stars_per_chip: int = 310
    pair_fraction: float = 0.08
    star_mag_range: tuple = (16.3, 23.6)
    galaxies_per_chip: float = 600.0
    galaxy_mag_range: tuple = (18.0, 27.5)
    count_slope: float = 0.33
    catalogue_mag_limit: float = 26.0
    size_at_i24_px: float = 3.6
    size_slope: float = -0.14
    size_scatter: float = 0.35
    e_sigma: float = 0.27
    e_max: float = 0.9
    shear_rms: float = 0.02
    detect_thresh: float = 1.5
    detect_minarea: int = 5
    psf_nodes: int = 10
    psf_truth_grid: int = 10
    psf_truth_phases: int = 3
    distortion: bool = True
    fast_optics: bool = False


def _rng(seed, kind, index, chip):
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(kind, int(index), int(chip))))


class ExactPSF:
    """``profile(x, y)`` straight from :func:`~.optics.wfpc2_psf` (no grid):
    exact but slow (0.2 s per position); for tests and the model grids."""

    def __init__(self, chip, state, wavelength_nm=DEFAULT_WAVELENGTH_NM):
        self.chip, self.state, self.wavelength_nm = int(chip), state, wavelength_nm

    def profile(self, x, y, flux=1.0):
        return self.state.psf(self.chip, x, y, self.wavelength_nm, flux=flux)


# --------------------------------------------------------------------------
# Model-PSF grid (Tiny Tim role)
# --------------------------------------------------------------------------

def model_grid_positions(n, shape=CHIP_SHAPE):
    """True positions of an ``n`` x ``n`` grid of cell centres, pixels."""
    xs = (np.arange(n) + 0.5) * shape[1] / n - 0.5
    ys = (np.arange(n) + 0.5) * shape[0] / n - 0.5
    X, Y = np.meshgrid(xs, ys)
    return X.ravel(), Y.ravel()


#: Steps of the R2 low-discrepancy sequence (Roberts 2018): sub-pixel
#: phases ``frac(0.5 + k a)`` that fill the unit square evenly.
_R2_STEPS = (0.7548776662466927, 0.5698402909980532)


def phased_grid(chip, n, shape=CHIP_SHAPE, distortion=True, phase=None):
    """Positions of an ``n`` x ``n`` grid of cell centres, each moved within
    its pixel to a chosen sub-pixel phase of its *observed* position.

    Why: the WF pixel undersamples the PSF, so a star's measured e depends
    on where it falls within a pixel (by up to ~0.1 in e1 between a star on
    a pixel centre and one on a pixel edge).  Stars at random positions
    average over that; a regular grid would not, so the grid's phases are
    spread evenly (R2 sequence) unless ``phase`` fixes them.

    Parameters
    ----------
    chip : int
        WFPC2 chip.
    n : int
        Grid positions per axis.
    shape : (int, int)
        Chip shape.
    distortion : bool
        Observed positions include the camera distortion.
    phase : (float, float), optional
        Offset of every observed position from its pixel centre, pixels, in
        [-0.5, 0.5).

    Returns
    -------
    x_true, y_true, x_obs, y_obs : ndarray
        0-based pixels.
    """
    xt, yt = model_grid_positions(n, shape)
    xo, yo = wfpc2.observed_position(chip, xt, yt) if distortion else (xt, yt)
    k = np.arange(xt.size)
    if phase is None:
        px, py = (0.5 + k * _R2_STEPS[0]) % 1.0 - 0.5, (0.5 + k * _R2_STEPS[1]) % 1.0 - 0.5
    else:
        px, py = np.full(xt.size, phase[0]), np.full(xt.size, phase[1])
    xo, yo = np.floor(np.asarray(xo) + 0.5) + px, np.floor(np.asarray(yo) + 0.5) + py
    xt, yt = wfpc2.corrected_position(chip, xo, yo) if distortion else (xo, yo)
    return np.asarray(xt), np.asarray(yt), xo, yo


def model_grid_chip(chip, focus_um, config=SimConfig(), psf=None):
    """Noiseless model-PSF stamps of one chip (the paper's Tiny Tim grid).

    Parameters
    ----------
    chip : int
        WFPC2 chip.
    focus_um : float
        Secondary-mirror despace, microns.
    config : SimConfig
        ``model_grid``, ``model_flux_dn``, ``shape``, ``distortion``.
    psf : object with ``profile(x, y)``, optional
        Default :class:`ExactPSF` of the model state at this focus.

    Returns
    -------
    image : ndarray, float32
        DN, noiseless, ``image[y, x]``.
    catalogue : Table
        ``id, chip, x, y`` (observed, 0-based pixels), ``x_true, y_true``,
        ``kind = "model_psf"``.
    """
    psf = psf or ExactPSF(chip, PSFState(f"model {focus_um:+.1f}um", focus_um=focus_um,
                                          fast=config.fast_optics))
    xt, yt, _, _ = phased_grid(chip, config.model_grid, config.shape, config.distortion)
    # 25 px (2.5") holds the core and first rings that omega* = 2 px moments see
    stamp = int(min(25, 2 * (config.shape[1] // config.model_grid // 2) - 1))
    sources = [{"x_true": x, "y_true": y, "flux": config.model_flux_dn, "profile": None, "stamp": stamp}
               for x, y in zip(xt, yt)]
    image, x_obs, y_obs = render_chip(chip, psf, sources, config.shape, config.distortion)
    n = len(xt)
    cat = Table({"id": np.arange(n) + 1000 * chip, "chip": np.full(n, chip), "x": x_obs, "y": y_obs,
                 "x_true": xt, "y_true": yt, "kind": np.full(n, "model_psf")})
    return image.astype(np.float32), cat


# --------------------------------------------------------------------------
# Star fields
# --------------------------------------------------------------------------

def _star_truth(rng, chip, config, detector):
    """Input star list of one chip: uniform positions, uniform magnitudes,
    plus close companions."""
    ny, nx = config.shape
    n = int(config.stars_per_chip)
    x = rng.uniform(2.0, nx - 3.0, n)
    y = rng.uniform(2.0, ny - 3.0, n)
    mag = rng.uniform(*config.star_mag_range, n)
    companion_of = np.full(n, -1)
    n_pairs = int(round(config.pair_fraction * n))
    hosts = rng.choice(n, n_pairs, replace=False)
    sep_px = rng.uniform(2.0, 4.5, n_pairs)
    angle = rng.uniform(0.0, 2 * np.pi, n_pairs)
    cx = np.clip(x[hosts] + sep_px * np.cos(angle), 2.0, nx - 3.0)
    cy = np.clip(y[hosts] + sep_px * np.sin(angle), 2.0, ny - 3.0)
    cmag = mag[hosts] + rng.uniform(0.0, 2.5, n_pairs)  # companions up to 10x fainter
    x, y = np.concatenate([x, cx]), np.concatenate([y, cy])
    mag = np.concatenate([mag, cmag])
    companion_of = np.concatenate([companion_of, hosts])
    ids = np.arange(x.size) + 10000 * chip
    truth = Table({"id": ids, "chip": np.full(x.size, chip), "x_true": x, "y_true": y, "mag": mag,
                   "flux_e": detector.flux_e(mag), "companion_of": np.where(companion_of >= 0,
                                                                           ids[np.maximum(companion_of, 0)], -1)})
    return truth


def _nearest_neighbour(x, y):
    """Distance to the nearest other object, pixels (N^2, fine for ~300)."""
    d = np.hypot(x[:, None] - x[None, :], y[:, None] - y[None, :])
    np.fill_diagonal(d, np.inf)
    return d.min(axis=1) if len(x) > 1 else np.full(len(x), np.inf)


def star_field_chip(chip, state, detector, rng, config=SimConfig(), psf=None):
    """One chip of a star field: image, catalogue and truth.

    Parameters
    ----------
    chip : int
        WFPC2 chip.
    state : PSFState
        The field's PSF.
    detector : DetectorModel
        Exposure, sky and noise.
    rng : numpy.random.Generator
        Randomness (positions, magnitudes, noise).
    config : SimConfig
        ``stars_per_chip``, ``pair_fraction``, ``star_mag_range``, ``shape``.
    psf : object with ``profile(x, y)``, optional
        Default a :class:`~.render.PSFGrid` of ``state``.

    Returns
    -------
    image : ndarray, float32
        DN, sky subtracted.
    catalogue : Table
        ``id, chip, x, y`` (observed, 0-based), ``mag``, ``kind = "star"``.
    truth : Table
        Inputs plus ``x, y`` observed, ``flux_dn``, ``peak_dn`` (noiseless
        brightest pixel, DN above sky), ``saturated`` (a pixel within 2 px
        reached the ADC limit), ``nearest_px`` (distance to the nearest other
        star), ``companion_of`` (id of the star a companion was put next to,
        or -1).
    """
    psf = psf or PSFGrid(chip, state.with_fast(config.fast_optics), nodes=config.psf_nodes,
                         distortion=config.distortion)
    truth = _star_truth(rng, chip, config, detector)
    sources = [{"x_true": r["x_true"], "y_true": r["y_true"], "flux": r["flux_e"], "profile": None,
                "stamp": 33 if r["flux_e"] > 1e5 else 21} for r in truth]
    image_e, x_obs, y_obs = render_chip(chip, psf, sources, config.shape, config.distortion)
    data, saturated = add_noise(image_e, detector, rng)
    truth["x"], truth["y"] = x_obs, y_obs
    truth["flux_dn"] = truth["flux_e"] / detector.gain
    ix = np.clip(np.rint(x_obs).astype(int), 0, config.shape[1] - 1)
    iy = np.clip(np.rint(y_obs).astype(int), 0, config.shape[0] - 1)
    peak, sat = np.zeros(len(truth)), np.zeros(len(truth), bool)
    for k, (i, j) in enumerate(zip(ix, iy)):
        win = (slice(max(j - 2, 0), j + 3), slice(max(i - 2, 0), i + 3))
        peak[k] = image_e[win].max() / detector.gain
        sat[k] = saturated[win].any()
    truth["peak_dn"], truth["saturated"] = peak, sat
    truth["nearest_px"] = _nearest_neighbour(x_obs, y_obs)
    cat = Table({"id": truth["id"], "chip": truth["chip"], "x": x_obs, "y": y_obs,
                 "mag": np.round(np.asarray(truth["mag"]), 3), "kind": np.full(len(truth), "star")})
    return data, cat, truth


# --------------------------------------------------------------------------
# Galaxy field
# --------------------------------------------------------------------------

def _power_law_mags(rng, n, lo, hi, slope):
    """Magnitudes with dN/dm ~ 10^(slope m) on [lo, hi] (inverse CDF)."""
    a, b = 10 ** (slope * lo), 10 ** (slope * hi)
    return np.log10(a + rng.uniform(size=n) * (b - a)) / slope


def _intrinsic_e(rng, n, sigma, e_max):
    """Intrinsic ellipticities (distortions): 2-D Gaussian, random angle,
    |e| < e_max by redrawing."""
    e = np.empty((n, 2))
    todo = np.arange(n)
    while todo.size:
        draw = rng.normal(0.0, sigma, (todo.size, 2))
        ok = np.hypot(draw[:, 0], draw[:, 1]) < e_max
        e[todo[ok]] = draw[ok]
        todo = todo[~ok]
    return e[:, 0], e[:, 1]


def galaxy_truth(rng, chip, config, detector, gamma):
    """Input galaxies of one chip (a Table; see :func:`galaxy_chip`)."""
    ny, nx = config.shape
    area = (nx * ny) / float(CHIP_SHAPE[0] * CHIP_SHAPE[1])
    n = rng.poisson(config.galaxies_per_chip * area)
    mag = _power_law_mags(rng, n, *config.galaxy_mag_range, config.count_slope)
    median = config.size_at_i24_px * 10 ** (config.size_slope * (mag - 24.0))
    hlr = np.clip(median * np.exp(rng.normal(0.0, config.size_scatter, n)), 0.3, 40.0)
    pure_disk = rng.uniform(size=n) < 0.4
    bulge_fraction = np.where(pure_disk, 0.0, rng.uniform(0.1, 0.6, n))
    bulge_hlr = hlr * rng.uniform(0.3, 0.7, n)
    e1, e2 = _intrinsic_e(rng, n, config.e_sigma, config.e_max)
    return Table({
        "id": np.arange(n) + 100000 * chip, "chip": np.full(n, chip),
        "x_true": rng.uniform(-0.5, nx - 0.5, n), "y_true": rng.uniform(-0.5, ny - 0.5, n),
        "mag": mag, "flux_e": detector.flux_e(mag),
        "disk_hlr_px": hlr, "bulge_hlr_px": bulge_hlr, "bulge_fraction": bulge_fraction,
        "e1_int": e1, "e2_int": e2,
        "gamma1": np.full(n, gamma[0]), "gamma2": np.full(n, gamma[1]),
    })


_GSPARAMS = galsim.GSParams(folding_threshold=5e-3, maxk_threshold=1e-3)


def galaxy_profile(row):
    """Unit-flux GalSim profile of one truth row: exponential disk plus de
    Vaucouleurs bulge (rounder, same angle), intrinsic e, then the shear."""
    e1, e2 = float(row["e1_int"]), float(row["e2_int"])
    disk = galsim.Exponential(half_light_radius=float(row["disk_hlr_px"]), gsparams=_GSPARAMS)
    disk = disk.shear(e1=e1, e2=e2)
    bf = float(row["bulge_fraction"])
    if bf > 0:
        r = float(row["bulge_hlr_px"])
        bulge = galsim.DeVaucouleurs(half_light_radius=r, trunc=8 * r, gsparams=_GSPARAMS)
        bulge = bulge.shear(e1=0.6 * e1, e2=0.6 * e2)
        profile = (1.0 - bf) * disk + bf * bulge
    else:
        profile = disk
    return profile.shear(g1=float(row["gamma1"]), g2=float(row["gamma2"]))


def detect_sources(data, detector, thresh=2.0, minarea=5):
    """Detect objects with sep, as FOCAS did for the paper's catalogue.

    Parameters
    ----------
    data : ndarray
        Sky-subtracted image, DN, ``data[y, x]``.
    detector : DetectorModel
        Exposure time and zero point for the magnitudes.
    thresh : float
        Detection threshold, units of the background rms (sep's matched
        3x3 filter is applied first).
    minarea : int
        Minimum number of pixels above threshold.

    Returns
    -------
    Table
        ``x, y`` (sep barycentres: 0-based pixels, centres on integers,
        :mod:`ksbcore.conventions`), ``area`` (pixels above threshold, px^2),
        ``flux_dn`` (Kron flux, 2.5 Kron radii), ``mag``, ``a, b, theta``
        (sep's isophotal shape), ``sep_flag``.
    """
    data = np.ascontiguousarray(data, dtype=np.float64)
    bkg = sep.Background(data, bw=64, bh=64, fw=3, fh=3)
    sub = data - bkg.back()
    objects = sep.extract(sub, thresh, err=bkg.globalrms, minarea=minarea,
                          deblend_nthresh=32, deblend_cont=0.005, clean=True)
    n = len(objects)
    if n == 0:
        return Table(names=("x", "y", "area", "flux_dn", "mag", "a", "b", "theta", "sep_flag"),
                     dtype=(float, float, int, float, float, float, float, float, int))
    x, y, a, b, theta = (objects[k].astype(float) for k in ("x", "y", "a", "b", "theta"))
    a, b = np.maximum(a, 0.5), np.maximum(b, 0.5)
    kron, kflag = sep.kron_radius(sub, x, y, a, b, theta, 6.0)
    kron = np.where(np.isfinite(kron) & (kron > 0), kron, 2.5)
    flux, _, fflag = sep.sum_ellipse(sub, x, y, a, b, theta, 2.5 * np.maximum(kron, 1.4), subpix=1,
                                     err=bkg.globalrms)
    with np.errstate(invalid="ignore", divide="ignore"):
        mag = np.where(flux > 0, detector.zeropoint_mag - 2.5 * np.log10(flux / detector.exptime_s), 99.0)
    return Table({"x": x, "y": y, "area": objects["npix"].astype(int), "flux_dn": flux, "mag": mag,
                  "a": a, "b": b, "theta": theta,
                  "sep_flag": (objects["flag"] | kflag | fflag).astype(int)})


def match_detections(det, truth, radius=2.5):
    """Match detections to input objects by observed position.

    Each detection takes the brightest input within ``radius`` pixels (the
    one that dominates its light); an input claimed by several detections
    keeps the nearest.

    Returns
    -------
    truth_index : ndarray of int
        Per detection, the row of ``truth`` (-1: no input there, a noise
        peak or a deblending fragment).
    separation : ndarray
        Distance to the matched input, pixels (NaN when unmatched).
    """
    nd = len(det)
    index, separation = np.full(nd, -1), np.full(nd, np.nan)
    if nd == 0 or len(truth) == 0:
        return index, separation
    dx = np.asarray(det["x"])[:, None] - np.asarray(truth["x"])[None, :]
    dy = np.asarray(det["y"])[:, None] - np.asarray(truth["y"])[None, :]
    d = np.hypot(dx, dy)
    near = d < radius
    flux = np.where(near, np.asarray(truth["flux_e"])[None, :], -np.inf)
    best = np.argmax(flux, axis=1)
    has = near.any(axis=1)
    index[has] = best[has]
    separation[has] = d[np.flatnonzero(has), best[has]]
    for t in np.unique(index[index >= 0]):  # one detection per input
        rows = np.flatnonzero(index == t)
        if rows.size > 1:
            keep = rows[np.argmin(separation[rows])]
            drop = rows[rows != keep]
            index[drop], separation[drop] = -1, np.nan
    return index, separation


def galaxy_chip(chip, pointing, gamma, rng, config=SimConfig(), psf=None, state=STRIP_STATE,
                detector=STRIP_DETECTOR):
    """One chip of one Survey-Strip pointing: image, catalogue and truth.

    Parameters
    ----------
    chip : int
        WFPC2 chip.
    pointing : str
        Pointing label, e.g. ``"01"``.
    gamma : (float, float)
        Input (reduced) shear of this chip, applied to every galaxy.
    rng : numpy.random.Generator
        Randomness (galaxies and noise).
    config : SimConfig
        Galaxy population, detection and image knobs.
    psf : object with ``profile(x, y)``, optional
        Default a :class:`~.render.PSFGrid` of ``state``.
    state : PSFState
        The pointing's PSF.
    detector : DetectorModel
        Exposure, sky and noise.

    Returns
    -------
    image : ndarray, float32
        DN, sky subtracted.
    catalogue : Table
        sep detections brighter than ``catalogue_mag_limit``: ``id, chip, x,
        y`` (0-based), ``area`` (px^2), ``mag``, ``kind = "galaxy"``.
    truth : Table
        Every input galaxy: ``id, chip, x_true, y_true, x, y`` (observed),
        ``mag, flux_e``, profile parameters (``disk_hlr_px, bulge_hlr_px,
        bulge_fraction``), intrinsic ``e1_int, e2_int`` (distortions before
        the shear), ``gamma1, gamma2``, and ``det_id`` (catalogue id of its
        detection, -1 if none), ``det_separation_px``.
    """
    psf = psf or PSFGrid(chip, state.with_fast(config.fast_optics), nodes=config.psf_nodes,
                         distortion=config.distortion)
    truth = galaxy_truth(rng, chip, config, detector, gamma)
    sources = []
    for row in truth:
        size = int(np.clip(2 * np.ceil(6.0 * row["disk_hlr_px"]) + 9, 25, 129))
        sources.append({"x_true": row["x_true"], "y_true": row["y_true"], "flux": row["flux_e"],
                        "profile": galaxy_profile(row), "stamp": size})
    image_e, x_obs, y_obs = render_chip(chip, psf, sources, config.shape, config.distortion)
    data, _ = add_noise(image_e, detector, rng)
    truth["x"], truth["y"] = x_obs, y_obs
    det = detect_sources(data, detector, config.detect_thresh, config.detect_minarea)
    index, separation = match_detections(det, truth)
    det_ids = np.arange(len(det)) + 100000 * chip + 1000000 * int(pointing)
    truth["det_id"] = np.full(len(truth), -1)
    truth["det_separation_px"] = np.full(len(truth), np.nan)
    matched = index >= 0
    truth["det_id"][index[matched]] = det_ids[matched]
    truth["det_separation_px"][index[matched]] = separation[matched]
    keep = np.asarray(det["mag"]) < config.catalogue_mag_limit
    cat = Table({"id": det_ids[keep], "chip": np.full(keep.sum(), chip),
                 "x": np.asarray(det["x"])[keep], "y": np.asarray(det["y"])[keep],
                 "area": np.asarray(det["area"])[keep], "mag": np.round(np.asarray(det["mag"])[keep], 3),
                 "kind": np.full(keep.sum(), "galaxy")})
    truth["in_catalogue"] = np.isin(truth["det_id"], cat["id"])
    return data, cat, truth
