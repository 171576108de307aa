"""Diagnostics: rotated-ellipticity profiles, chip statistics, tab:stats, the
simple model of section "comb", reduction factors, galaxy subsamples and the
validity error model of section "validity".

Everything here is a function of arrays or tables, with no state.  Pixels are
0-based, in (x, y) order (not numpy axis order), and every ellipticity is the
distortion ``e = (J11 - J22, 2 J12) / (J11 + J22)`` of eq:epsilon_def; see
:mod:`ksbcore.conventions`.  Rotated ellipticities ``e1r, e2r`` are taken
about the chip centre (:data:`ksbcore.conventions.CHIP_CENTER`), each object
in its own chip's frame.

Errors
    Every ``*_err`` column is the standard error of the mean over objects,
    ``std(ddof=1) / sqrt(n)``, NaN for fewer than 2 objects.  Chip-averaged
    statistics pool the objects of the chips asked for (by default the three
    WF chips 2, 3, 4, as the paper does) with equal weight per object, so a
    chip with more objects counts more.  For a deterministic grid (the camera
    distortion) the error measures the spread over the grid, not noise.
"""

import numpy as np
from astropy.table import Table, vstack

from . import flags
from .correct import correct
from .moments import measure_moments
from .psf import psf_moments
from .selection import used_for_psf

from .shapes import rotate_ellipticity
from .vocabulary import Stage
from .wfpc2_geometry import CHIP_CENTER, CHIP_CORNER_RADIUS, WF_CHIPS

# Defaults (WF_CHIPS, CHIP_CENTER, CHIP_CORNER_RADIUS) are WFPC2's, the paper's
# instrument; the pipeline passes its data set's instrument's values.
#: The paper's subsample bounds (section "Strip", tab:stats note d), pixels.
SMALL_RANGE = (1.0, 1.5)
LARGE_MIN = 1.5
#: Upper bound on the ellipticity modulus (section "Strip": e < 1).
E_MAX = 1.0
#: Lower bound on the galaxy weight width, pixels (section "w_choice").
OMEGA_MIN = 2.0

#: Columns of :func:`stats_table`, in order (shared/DESIGN.md, tab:stats).
STATS_COLUMNS = ("sample", "corrections", "n", "e1r", "e2r", "e1", "e2", "sigma_e",
                 "e1r_err", "e2r_err", "e1_err", "e2_err")


# --- averages -----------------------------------------------------------------

def _mean_and_error(values):
    """Mean and standard error of the mean over axis 0 (NaN for n < 2)."""
    n = values.shape[0]
    if n == 0:
        return np.full(values.shape[1:], np.nan), np.full(values.shape[1:], np.nan)
    mean = values.mean(axis=0)
    if n < 2:
        return mean, np.full(values.shape[1:], np.nan)
    return mean, values.std(axis=0, ddof=1) / np.sqrt(n)


def chip_statistics(e1, e2, x, y, chip=None, *, chips=WF_CHIPS, mask=None, center=CHIP_CENTER):
    """Chip-averaged ellipticity statistics (one row of tab:stats).

    Parameters
    ----------
    e1, e2 : array_like
        Ellipticities in each object's chip frame (eq:epsilon_def).
    x, y : array_like
        Positions on the chip, 0-based pixels in (x, y) order.
    chip : array_like of int, optional
        Chip of each object; with it, only objects on ``chips`` are used.
    chips : sequence of int
        Chips to average over (default the WF chips 2, 3, 4).
    mask : array_like of bool, optional
        Objects to use (before the chip and finiteness cuts).
    center : (float, float) or (array, array)
        Chip centre for the rotated ellipticities, pixels: one for every
        object, or one per object (arrays of the length of ``e1``).

    Returns
    -------
    dict
        ``n`` (objects used: finite e1, e2), the means ``e1r, e2r, e1, e2``,
        ``sigma_e`` with ``sigma_e^2 = <e^2>/2 = (<e1^2> + <e2^2>)/2``
        (tab:stats note b), and ``e1r_err, e2r_err, e1_err, e2_err``, the
        standard errors of the means over objects.  NaN where there are no
        objects (errors also for a single object).
    """
    e1, e2 = np.asarray(e1, float), np.asarray(e2, float)
    x, y = np.asarray(x, float), np.asarray(y, float)
    use = np.isfinite(e1) & np.isfinite(e2)
    if mask is not None:
        use &= np.asarray(mask, bool)
    if chip is not None:
        use &= np.isin(np.asarray(chip), np.asarray(chips))
    xc, yc = (np.broadcast_to(np.asarray(c, float), e1.shape)[use] for c in center)
    e1r, e2r = rotate_ellipticity(e1[use], e2[use], x[use], y[use], (xc, yc))
    stack = np.stack([e1r, e2r, e1[use], e2[use]], axis=-1)
    mean, err = _mean_and_error(stack)
    n = int(use.sum())
    sigma_e = float(np.sqrt(0.5 * np.mean(e1[use] ** 2 + e2[use] ** 2))) if n else np.nan
    out = {"n": n, "sigma_e": sigma_e}
    for k, name in enumerate(("e1r", "e2r", "e1", "e2")):
        out[name] = float(mean[k])
        out[name + "_err"] = float(err[k])
    return out


def radial_profile(x, y, e1, e2, bins=8, rmax=CHIP_CORNER_RADIUS, center=CHIP_CENTER):
    """Profile of the rotated ellipticity with radius about the chip centre.

    Parameters
    ----------
    x, y : array_like
        Positions on the chip, 0-based pixels in (x, y) order.  Objects of
        several chips may be mixed: each is taken about the same ``center`` of
        its own chip, as the paper's profiles averaged over the chips.
    e1, e2 : array_like
        Ellipticities in the chip frame (eq:epsilon_def).  Non-finite values
        are left out.
    bins : int or array_like
        Number of equal bins in ``[0, rmax]``, or the bin edges (pixels).
    rmax : float
        Outer radius, pixels (default the chip corner, 565.7 px).
    center : (float, float)
        Chip centre, pixels.

    Returns
    -------
    astropy.table.Table
        One row per bin: ``r`` (bin centre), ``r_lo, r_hi`` (edges), ``r_mean``
        (mean radius of the objects in the bin), pixels; ``n``; the means
        ``e1r, e2r`` and their standard errors ``e1r_err, e2r_err``.  NaN
        means for empty bins, NaN errors for fewer than 2 objects.

    Examples
    --------
    A purely radial field with ``|e| = 0.1`` gives ``e1r = 0.1, e2r = 0``:

    >>> import numpy as np
    >>> phi = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    >>> x, y = 399.5 + 100 * np.cos(phi), 399.5 + 100 * np.sin(phi)
    >>> prof = radial_profile(x, y, 0.1 * np.cos(2 * phi), 0.1 * np.sin(2 * phi), bins=[0, 200])
    >>> print(round(float(prof["e1r"][0]), 12), round(float(prof["e2r"][0]), 12) + 0.0)
    0.1 0.0
    """
    x, y = np.asarray(x, float), np.asarray(y, float)
    e1, e2 = np.asarray(e1, float), np.asarray(e2, float)
    edges = np.linspace(0.0, rmax, int(bins) + 1) if np.ndim(bins) == 0 else np.asarray(bins, float)
    nbin = edges.size - 1
    r = np.hypot(x - center[0], y - center[1])
    e1r, e2r = rotate_ellipticity(e1, e2, x, y, center)
    index = np.digitize(r, edges) - 1
    # the outer edge belongs to the last bin
    index[r == edges[-1]] = nbin - 1
    use = np.isfinite(e1r) & np.isfinite(e2r) & (index >= 0) & (index < nbin)
    index = index[use]
    n = np.bincount(index, minlength=nbin)
    out = Table()
    out["r"] = 0.5 * (edges[:-1] + edges[1:])
    out["r_lo"], out["r_hi"] = edges[:-1], edges[1:]
    with np.errstate(invalid="ignore", divide="ignore"):
        out["r_mean"] = np.bincount(index, r[use], nbin) / n
        out["n"] = n
        for name, values in (("e1r", e1r[use]), ("e2r", e2r[use])):
            total = np.bincount(index, values, nbin)
            mean = total / n
            square = np.bincount(index, values**2, nbin)
            var = (square - n * mean**2) / (n - 1)
            out[name] = mean
            out[name + "_err"] = np.where(n > 1, np.sqrt(np.clip(var, 0, None) / n), np.nan)
    for name in ("r", "r_lo", "r_hi", "r_mean"):
        out[name].unit = "pix"
    return out


# --- tab:stats ------------------------------------------------------------------

def stats_row(sample, corrections, e1, e2, x, y, chip=None, *, chips=WF_CHIPS, mask=None, center=CHIP_CENTER):
    """One row of tab:stats as a dict with the :data:`STATS_COLUMNS` keys."""
    stats = chip_statistics(e1, e2, x, y, chip, chips=chips, mask=mask, center=center)
    return {"sample": sample, "corrections": corrections, **stats}


def _stage_columns(table, stage):
    return table["e1" + stage.suffix], table["e2" + stage.suffix]


def stats_table(distortion=None, stars=None, model_psf_by_focus=None, galaxies=None, *,
                star_fields=None, chips=WF_CHIPS, e_max=E_MAX, bad_bits=None, centers=None):
    """The paper's tab:stats: chip-averaged ellipticities per sample and stage.

    Parameters
    ----------
    distortion : Table, optional
        Camera distortion ellipticity ``e^phi`` (eq:epsilon_phi) on a grid:
        ``chip, x, y, e1, e2``.  Row "camera distortion".
    stars : dict of str -> Table, optional
        Star field name -> star table with ``chip, x, y, e1, e2`` (raw,
        observed) and ``e1_da, e2_da`` (corrected for camera distortion and
        PSF anisotropy with the fitted PSF model, as the galaxies), and a
        boolean ``selected`` (stars used for the PSF model; else
        ``flags == 0``).  Rows "stars <field>" for "" and "d,a".
    model_psf_by_focus : dict of str -> Table, optional
        Focus label (e.g. "-1.5um") -> model PSF table ``chip, x, y, e1, e2,
        flags``.  Rows "model PSF <label>" (the paper's Tiny Tim rows).
    galaxies : Table, optional
        Galaxy table of :meth:`ksbcore.pipeline.Pipeline.galaxies`: ``chip, x,
        y, flags``, boolean size subsamples ``small`` and ``large``, and the
        stage ellipticities ``e1, e2`` (raw), ``e1_d, e2_d``, ``e1_da, e2_da``,
        ``e1_dai, e2_dai``.  Rows "small galaxies" for "", "d", "d,a" and
        "large galaxies" for "", "d", "d,a", "d,a,i" (the paper does not
        correct small galaxies for the isotropic PSF: section "budget").
    star_fields : sequence of str, optional
        Star fields combined into the PSF model; when more than one, a row
        "stars A+B" of the combined stars comes first.
    chips : sequence of int
        Chips averaged over (default WF chips 2, 3, 4).
    e_max : float
        Galaxies are kept at each stage only if that stage's ``|e| < e_max``
        (section "Strip": e < 1).
    bad_bits : int, optional
        Galaxy flag bits that exclude a galaxy from every stage (default
        :data:`ksbcore.flags.BAD_MOMENTS`, a bad raw measurement).

    centers : callable, optional
        ``centers(chip) -> (xc, yc)``, the chip centres of an array of chips
        (e.g. :meth:`ksbcore.instrument.Instrument.centers`); default
        :data:`CHIP_CENTER` for every chip.

    Returns
    -------
    astropy.table.Table
        Columns :data:`STATS_COLUMNS`; ``sigma_e^2 = <e^2>/2``; errors are
        standard errors of the mean over objects (module docstring).
    """
    bad_bits = flags.BAD_MOMENTS if bad_bits is None else bad_bits

    def center(table):
        return CHIP_CENTER if centers is None else centers(np.asarray(table["chip"]))

    rows = []
    if distortion is not None:
        d = distortion
        rows.append(stats_row("camera distortion", "", d["e1"], d["e2"], d["x"], d["y"], d["chip"], chips=chips,
                              center=center(d)))
    if stars:
        groups = []
        names = list(star_fields or [])
        if len(names) > 1 and all(n in stars for n in names):
            groups.append(("+".join(names), vstack([stars[n] for n in names], metadata_conflicts="silent")))
        groups += list(stars.items())
        for name, table in groups:
            good = used_for_psf(table)
            for stage in (Stage.RAW, Stage.DA):
                if stage is not Stage.RAW and "e1" + stage.suffix not in table.colnames:
                    continue
                e1, e2 = _stage_columns(table, stage)
                rows.append(stats_row(f"stars {name}", stage.label, e1, e2, table["x"], table["y"], table["chip"],
                                      chips=chips, mask=good, center=center(table)))
    for label, table in (model_psf_by_focus or {}).items():
        good = np.asarray(table["flags"]) == 0 if "flags" in table.colnames else None
        rows.append(stats_row(f"model PSF {label}", "", table["e1"], table["e2"], table["x"], table["y"],
                              table["chip"], chips=chips, mask=good, center=center(table)))
    if galaxies is not None:
        g = galaxies
        ok = (np.asarray(g["flags"]) & bad_bits) == 0
        for sample, stages in (("small", (Stage.RAW, Stage.D, Stage.DA)), ("large", tuple(Stage))):
            for stage in stages:
                e1, e2 = _stage_columns(g, stage)
                with np.errstate(invalid="ignore"):
                    keep = ok & np.asarray(g[sample], bool) & (np.hypot(e1, e2) < e_max)
                rows.append(stats_row(f"{sample} galaxies", stage.label, e1, e2, g["x"], g["y"], g["chip"],
                                      chips=chips, mask=keep, center=center(g)))
    table = Table(rows=[[row[c] for c in STATS_COLUMNS] for row in rows] or None, names=STATS_COLUMNS,
                  dtype=[str, str, int] + [float] * 9)
    table.meta["description"] = ("Chip-averaged ellipticities (tab:stats of Rhodes, Refregier & Groth 2000); "
                                 "errors are standard errors of the mean over objects; "
                                 "sigma_e^2 = <e1^2 + e2^2>/2")
    table.meta["chips"] = list(map(int, chips))
    return table


# --- simple models ----------------------------------------------------------

def comb_model(dprime, g, e_star, gamma_cam):
    """Observed ellipticity of an intrinsically round galaxy (eq:comb).

    .. math::
        \\epsilon_i' = \\left[1 - \\left(\\frac{g}{d'}\\right)^2\\right] 2\\gamma_i
        + \\left(\\frac{g}{d'}\\right)^2 \\epsilon_i^*

    to first order in the distortion and the PSF ellipticity.  The relation is
    linear and the same for each component, so it holds for ``e1, e2`` and for
    the rotated ``e1r, e2r`` alike.

    Parameters
    ----------
    dprime : array_like
        Observed unweighted radius d' of the galaxy (eq:d_obs), pixels.
    g : array_like
        PSF radius (eq:pij_decomp), pixels (the paper's g ~ 0.89).
    e_star : array_like
        Observed star ellipticity at the galaxy, including the camera
        distortion (the d' -> g limit).
    gamma_cam : array_like
        Camera distortion shear; ``2 gamma = e^phi`` (eq:epsilon_phi) is the
        d' -> infinity limit.

    Returns
    -------
    ndarray
        Predicted observed ellipticity component(s), broadcast over the inputs.
    """
    ratio = (np.asarray(g, float) / np.asarray(dprime, float)) ** 2
    return (1.0 - ratio) * 2.0 * np.asarray(gamma_cam, float) + ratio * np.asarray(e_star, float)


def intrinsic_size(dprime, g):
    """Intrinsic unweighted radius ``d = sqrt(d'^2 - g^2)`` (eq:d_obs), pixels;
    NaN where ``d' <= g``."""
    d2 = np.asarray(dprime, float) ** 2 - np.asarray(g, float) ** 2
    with np.errstate(invalid="ignore"):
        return np.where(d2 > 0, np.sqrt(np.where(d2 > 0, d2, np.nan)), np.nan)


def reduction_factor(d, g):
    """Pre-deconvolution reduction factor ``f_d = g^2 / (d^2 + g^2)`` (eq:fd).

    The observed ellipticity of a round unweighted source is ``f_d e^p``.
    ``d`` is the *intrinsic* radius; since ``d'^2 = d^2 + g^2`` (eq:d_obs),
    ``f_d = (g / d')^2`` in terms of the observed radius.  The paper's
    ``<d'> = 1.26`` and 2.16 px with ``g = 0.89`` px give ``f_d`` = 0.50 and 0.17:

    >>> round(float(reduction_factor(intrinsic_size(1.26, 0.89), 0.89)), 2)
    0.5
    """
    d, g = np.asarray(d, float), np.asarray(g, float)
    return g**2 / (d**2 + g**2)


def reduction_factor_deconv(d, g):
    """Post-deconvolution reduction factor ``f_d^deconv = (g / d)^2``
    (eq:fd_deconv), ``d`` the intrinsic radius (pixels).  The paper's large
    galaxies, ``<d'> = 2.58`` px with ``g = 0.89`` px, give 0.135 (the paper
    quotes 0.13):

    >>> round(float(reduction_factor_deconv(intrinsic_size(2.58, 0.89), 0.89)), 3)
    0.135
    """
    d, g = np.asarray(d, float), np.asarray(g, float)
    with np.errstate(divide="ignore"):
        return (g / d) ** 2


def weight_rule_rrg(area, omega_min=OMEGA_MIN):
    """The paper's galaxy weight width ``omega = max(omega_min, sqrt(A / pi))``
    (section "w_choice"), pixels.

    Parameters
    ----------
    area : array_like
        Detection area A, pixels^2.  Non-finite or missing areas get
        ``omega_min``.
    omega_min : float
        Lower bound, pixels (the paper's 2, the star weight width).
    """
    area = np.asarray(area, float)
    with np.errstate(invalid="ignore"):
        radius = np.sqrt(np.where(np.isfinite(area) & (area > 0), area, 0.0) / np.pi)
    return np.maximum(float(omega_min), radius)


def subsample_masks(dprime, e, small_range=SMALL_RANGE, large_min=LARGE_MIN, e_max=E_MAX):
    """Galaxy subsamples of section "Strip" and tab:stats.

    Parameters
    ----------
    dprime : array_like
        Observed radius d' = sqrt(d2) of the raw measured moments, pixels.
    e : array_like
        Ellipticity modulus used for the cut (the stage's ``|e|``).  Pass
        ``None`` for no ellipticity cut.
    small_range : (float, float)
        Small galaxies: ``lo < d' < hi`` (paper 1.0, 1.5 px).
    large_min : float
        Large galaxies: ``d' > large_min`` (paper: 1.5 px in tab:stats, 1.2 px
        in the profile figures).
    e_max : float
        Keep ``e < e_max`` (paper 1).

    Returns
    -------
    dict
        ``small`` and ``large`` boolean arrays (NaN sizes or e are False).
    """
    dprime = np.asarray(dprime, float)
    with np.errstate(invalid="ignore"):
        keep = np.ones(dprime.shape, bool) if e is None else np.asarray(e, float) < e_max
        small = keep & (dprime > small_range[0]) & (dprime < small_range[1])
        large = keep & (dprime > large_min)
    return {"small": small, "large": large}


# --- validity error model (section "validity") ----------------------------

#: Pixels rendered per FFT batch in :func:`validity_errors` (bounds the memory).
_RENDER_BATCH_PIXELS = 4_000_000


def _gaussian_ft(kx, ky, cov, x0, y0):
    """FT of a unit-flux Gaussian of covariance ``cov`` (pixels^2) centred at
    (x0, y0), on angular frequencies ``kx, ky`` (radians per pixel)."""
    c11, c12, c22 = cov[..., 0, 0, None, None], cov[..., 0, 1, None, None], cov[..., 1, 1, None, None]
    quad = c11 * kx**2 + 2 * c12 * kx * ky + c22 * ky**2
    return np.exp(-0.5 * quad - 1j * (kx * x0 + ky * y0))


def _tile_psf(psf, size):
    """PSF stamp cropped or zero-padded to ``size x size`` about its brightest
    pixel, normalised to unit sum, with that pixel at ``size // 2``."""
    psf = np.asarray(psf, float)
    py, px = np.unravel_index(np.argmax(psf), psf.shape)
    out = np.zeros((size, size))
    half = size // 2
    y0, x0 = max(0, py - half), max(0, px - half)
    y1, x1 = min(psf.shape[0], py - half + size), min(psf.shape[1], px - half + size)
    out[y0 - (py - half):y1 - (py - half), x0 - (px - half):x1 - (px - half)] = psf[y0:y1, x0:x1]
    return out / out.sum()


def gaussian_psf_stamp(p11, p12, p22, scale=0.1, size=None):
    """An elliptical Gaussian PSF stamp with unweighted moments ``P_ij``
    (pixels^2), sampled on a grid of ``scale`` pixels (e.g. 0.1 for 10x
    oversampling), for :func:`validity_errors`."""
    cov = np.array([[p11, p12], [p12, p22]], float) / scale**2
    if size is None:
        size = 2 * int(np.ceil(8 * np.sqrt(max(p11, p22)) / scale)) + 1
    c = np.arange(size) - size // 2
    x, y = np.meshgrid(c, c)
    inv = np.linalg.inv(cov)
    img = np.exp(-0.5 * (inv[0, 0] * x**2 + 2 * inv[0, 1] * x * y + inv[1, 1] * y**2))
    return img / img.sum()


def _scale_moments(table, q):
    """Moments measured on a grid ``q`` times finer than the WFPC2 pixel,
    expressed in WFPC2 pixels (lengths / q)."""
    out = table.copy()
    for name in out.colnames:
        if name in ("x", "y", "omega"):
            out[name] = np.asarray(out[name], float) / q
        elif name.startswith("j") and name[1:].isdigit():
            out[name] = np.asarray(out[name], float) / q ** len(name[1:])
        elif name == "d2":
            out[name] = np.asarray(out[name], float) / q**2
    return out


def validity_errors(psf, sizes=(1.0, 1.5, 2.0, 3.0, 4.0), ellipticities=np.linspace(0.0, 0.8, 9), *,
                    scale=0.1, omega_star=2.0, omega_min=OMEGA_MIN, method="improved", n_angles=4,
                    delta_e=0.05):
    """Residual PSF-correction errors, the simulation of section "validity".

    Elliptical Gaussian galaxies of unweighted radius ``d`` (eq:d_def) and
    ellipticity modulus ``e`` at ``n_angles`` position angles are convolved
    (by FFT) with the given PSF, measured with ``omega = max(omega_min, d)``
    by :func:`ksbcore.moments.measure_moments`, corrected for the PSF
    (stages a, i; :func:`ksbcore.correct.correct`) with the PSF moments the
    star weight ``omega_star`` gives (:func:`ksbcore.psf.psf_moments`), and
    compared with the true weighted ellipticity

    .. math::
        \\epsilon^{\\rm true}_i = \\epsilon_i \\left[1 + \\left(\\frac{d}{\\omega_g}\\right)^2
        (1 - \\epsilon^2)\\right]^{-1}

    (``omega_g`` of eq:omega_g).  The error ``Delta e_i = e_corrected - e_true``
    is then summarised by the model eq:error_model,
    ``Delta e_i = Delta e_i(0) + f(e) ehat_i``, and eq:delta_delta_e,
    ``h(e) = [f'(e) + f(e) / e] / 2`` (fig:errors).  No noise is added, so
    only the systematic errors of the method remain.

    Parameters
    ----------
    psf : 2-D array or (p11, p12, p22)
        An oversampled PSF image (``psf[y, x]``, any normalisation, sampled on
        ``scale`` pixels; e.g. from an optics model), or the unweighted PSF
        moments ``P_ij`` (pixels^2) of an elliptical Gaussian PSF.
    sizes : sequence of float
        Intrinsic radii d, pixels (paper: 1.0 < d < 4.0).
    ellipticities : sequence of float
        Ellipticity moduli e in [0, 1); 0 is added if absent (for
        ``Delta e(0)``).
    scale : float
        Pixel of the PSF image and of the rendered galaxies, in WFPC2 pixels
        (paper: 0.1, 10x oversampled).  Results are in WFPC2 pixels.
    omega_star : float
        Star weight width for the PSF moments, pixels (paper: 2).
    omega_min : float
        Lower bound of the galaxy weight width, pixels.
    method : str
        Passed to :func:`ksbcore.psf.psf_moments` and
        :func:`ksbcore.correct.correct`.
    n_angles : int
        Position angles ``k pi / n_angles``; an even number >= 2 makes the
        unit vectors ``ehat`` sum to zero so ``f`` and ``Delta e(0)`` separate.
    delta_e : float
        Ellipticity change for the column ``h_delta = h * delta_e``
        (fig:errors c uses 0.05).

    Returns
    -------
    astropy.table.Table
        One row per (d, e): ``d, e, omega, omega_g`` (pixels), ``de0_1, de0_2``
        (``Delta e(0)`` of that d, the e = 0 galaxy), ``f``, ``h``,
        ``h_delta``, ``de_mean1, de_mean2`` (mean error over the angles; the
        model says it equals ``Delta e(0)``), ``de_rms`` (rms over angles of
        the part the model leaves out).  Meta: the PSF's ``g`` and ``e1, e2``.
    """
    q = 1.0 / float(scale)
    if np.ndim(psf) == 1:
        psf = gaussian_psf_stamp(*psf, scale=scale)
    psf = np.asarray(psf, float)
    sizes = np.asarray(sizes, float)
    es = np.unique(np.concatenate([[0.0], np.asarray(ellipticities, float)]))
    if np.any(es >= 1) or np.any(es < 0):
        raise ValueError(f"validity_errors: ellipticities must lie in [0, 1), got {es.min()} .. {es.max()}")
    angles = np.arange(n_angles) * np.pi / n_angles

    # PSF moments with the star weight, as in section "stars".
    psf_size = 2 * int(np.ceil(8 * omega_star * q)) + 1
    star = _tile_psf(psf, psf_size)
    c = psf_size // 2
    star_moments = _scale_moments(measure_moments(star, [c], [c], omega_star * q), q)
    pmom = psf_moments(star_moments, omega_star, method=method)

    rows = []
    for d in sizes:
        omega = max(omega_min, d)
        a_max = d * np.sqrt(1 + es.max())
        half = int(np.ceil(6 * max(omega, a_max) * q))
        size = 2 * half
        tile_psf = np.fft.rfft2(np.fft.ifftshift(_tile_psf(psf, size)))
        ky = 2 * np.pi * np.fft.fftfreq(size)[:, None]
        kx = 2 * np.pi * np.fft.rfftfreq(size)[None, :]
        ee, aa = np.meshgrid(es, angles, indexing="ij")
        ee, aa = ee.ravel(), aa.ravel()
        e1, e2 = ee * np.cos(2 * aa), ee * np.sin(2 * aa)
        # J = d^2 [[1 + e1, e2], [e2, 1 - e1]] (eq:d_def, eq:epsilon_def), in fine pixels
        cov = (d * q) ** 2 * np.stack([np.stack([1 + e1, e2], -1), np.stack([e2, 1 - e1], -1)], -2)
        # lay the tiles side by side in one image so that one measure_moments
        # call measures them all; render them in batches to bound the memory
        ncol = int(np.ceil(np.sqrt(len(ee))))
        nrow = int(np.ceil(len(ee) / ncol))
        mosaic = np.zeros((nrow * size, ncol * size))
        tiles = mosaic.reshape(nrow, size, ncol, size).transpose(0, 2, 1, 3)  # a view
        row, col = np.divmod(np.arange(len(ee)), ncol)
        batch = max(1, int(_RENDER_BATCH_PIXELS // size**2))
        for start in range(0, len(ee), batch):
            part = slice(start, start + batch)
            images = np.fft.irfft2(_gaussian_ft(kx, ky, cov[part], 0.0, 0.0) * tile_psf, s=(size, size))
            tiles[row[part], col[part]] = np.fft.fftshift(images, axes=(-2, -1))
        xc, yc = col * size + half, row * size + half
        measured = _scale_moments(measure_moments(mosaic, xc, yc, omega * q), q)
        psf_rows = pmom[np.zeros(len(ee), int)]
        corrected = correct(measured, psf_rows, phi=None, stages="ai", method=method)
        omega_g = np.asarray(corrected["omega_g"], float)
        factor = 1.0 / (1.0 + (d / omega_g) ** 2 * (1 - ee**2))
        de1 = np.asarray(corrected["e1"], float) - e1 * factor
        de2 = np.asarray(corrected["e2"], float) - e2 * factor
        shape = (es.size, n_angles)
        de1, de2 = de1.reshape(shape), de2.reshape(shape)
        hat1, hat2 = np.cos(2 * angles)[None, :], np.sin(2 * angles)[None, :]
        f = np.mean(de1 * hat1 + de2 * hat2, axis=1)
        f[es == 0] = 0.0
        de0_1, de0_2 = de1[es == 0].mean(), de2[es == 0].mean()
        model1 = de0_1 + f[:, None] * hat1
        model2 = de0_2 + f[:, None] * hat2
        rms = np.sqrt(np.mean((de1 - model1) ** 2 + (de2 - model2) ** 2, axis=1))
        # h = [f' + f / e] / 2 (eq:delta_delta_e); at e = 0, f / e -> f'(0)
        fprime = np.gradient(f, es) if es.size > 1 else np.zeros_like(f)
        with np.errstate(invalid="ignore", divide="ignore"):
            h = 0.5 * (fprime + np.where(es > 0, f / np.where(es > 0, es, 1), fprime))
        for k, e in enumerate(es):
            rows.append((d, e, omega, float(omega_g.reshape(shape)[k].mean()), de0_1, de0_2, f[k], h[k],
                         h[k] * delta_e, de1[k].mean(), de2[k].mean(), rms[k]))
    names = ("d", "e", "omega", "omega_g", "de0_1", "de0_2", "f", "h", "h_delta", "de_mean1", "de_mean2",
             "de_rms")
    out = Table(rows=rows, names=names)
    for name in ("d", "omega", "omega_g"):
        out[name].unit = "pix"
    out.meta.update(g=float(pmom["g"][0]), e1=float(pmom["e1"][0]), e2=float(pmom["e2"][0]),
                    omega_star=float(omega_star), scale=float(scale), method=method, delta_e=float(delta_e))
    return out
