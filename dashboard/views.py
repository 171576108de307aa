"""Compute-for-display: the small tables each view plots, from a pipeline Result.

A thin driver over :mod:`ksbcore.diagnostics` (profiles, subsamples, the
validity simulation) and the pipeline's tables: no physics is implemented
here, only selection of rows and calls.  Every function is pure
(results and settings in, tables out) so the unit tests can check the plotted
numbers without a browser.

Galaxy stages are named as in tab:stats: ``"raw"`` (suffix ``""``), ``"d"``,
``"d,a"``, ``"d,a,i"`` (column suffixes of :data:`STAGE_SUFFIX`).
"""

import dataclasses
import functools
import io

import numpy as np
from astropy.table import Table, vstack

from ksbcore import diagnostics
from ksbcore import flags as fl
from ksbcore.vocabulary import Stage

#: Stage title -> column suffix (:class:`ksbcore.vocabulary.Stage`).
STAGE_SUFFIX = {s.title: s.suffix for s in Stage}


def _piece(method):
    """A Result piece made by the pipeline method ``method`` on first access
    (the pipeline caches it on the parameters it depends on)."""
    return functools.cached_property(lambda self: getattr(self.pipeline, method)(self._asked))


class LazyResult:
    """A :class:`ksbcore.pipeline.Result` whose pieces are fetched from the
    pipeline only when asked for.

    Each attribute calls the pipeline method that makes it (cached there on
    the parameters it depends on): a tab that shows only galaxy profiles never
    waits for tab:stats or the shear, and one that shows only stars never
    waits for the galaxies to be re-corrected.  ``stats`` and ``shear`` come
    from :meth:`ksbcore.pipeline.Pipeline.run`.  Attributes as ``Result``.
    """

    def __init__(self, pipeline, params):
        self.pipeline = pipeline
        # the parameters used: the data set's star fields, its instrument's chips and distortion
        self.params = pipeline.resolve(params)
        self._asked = params

    distortion = _piece("distortion_grid")
    stars = _piece("stars")
    psf_grid = _piece("psf_grid")
    model_psf = _piece("model_psf")
    psf_model = _piece("psf_model")
    galaxies = _piece("galaxies")

    @functools.cached_property
    def full(self):
        """The pipeline's complete Result (tab:stats, the shear, ...)."""
        return self.pipeline.run(self._asked)

    @property
    def stats(self):
        return self.full.stats

    @property
    def shear(self):
        return self.full.shear
STAGE_LABELS = {"raw": "raw (no correction)", "d": "d: camera distortion", "d,a": "d,a: + PSF anisotropy",
                "d,a,i": "d,a,i: + isotropic PSF"}
STAR_BAD = fl.BAD_MOMENTS | fl.PSF_INVALID | fl.STAR_REJECTED


def _chips_mask(table, chips):
    return np.isin(np.asarray(table["chip"]), list(chips))


def profile_table(table, e1="e1", e2="e2", *, bins, chips, mask=None):
    """Radial profile (:func:`ksbcore.diagnostics.radial_profile`) of the rows
    of ``table`` on ``chips`` (and ``mask``), about each chip's centre."""
    if table is None or len(table) == 0:
        return diagnostics.radial_profile(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), bins=bins)
    use = _chips_mask(table, chips)
    if mask is not None:
        use &= np.asarray(mask, bool)
    return diagnostics.radial_profile(np.asarray(table["x"])[use], np.asarray(table["y"])[use],
                                      np.asarray(table[e1])[use], np.asarray(table[e2])[use], bins=bins)


def good_stars(table):
    """Stars the PSF model uses (``selected``, else unflagged)."""
    if "selected" in table.colnames:
        return np.asarray(table["selected"], bool)
    return (np.asarray(table["flags"]) & STAR_BAD) == 0


_COMBINED = {}


def star_table(result, field):
    """One star field's table, or every field stacked for ``"combined"``
    (kept per star-table dict, which the pipeline caches: vstack is slow)."""
    if field in result.stars:
        return result.stars[field]
    names = tuple(result.params.star_fields) or tuple(result.stars)
    key = (id(result.stars), names)
    hit = _COMBINED.get(key)
    if hit is None or hit[0] is not result.stars:
        if len(_COMBINED) >= 16:
            _COMBINED.pop(next(iter(_COMBINED)))
        tables = [result.stars[n] for n in names if n in result.stars]
        hit = _COMBINED[key] = (result.stars, vstack(tables, metadata_conflicts="silent") if tables else None)
    return hit[1]


def combined_label(result):
    return "+".join(result.params.star_fields)


# --- fig:inst -------------------------------------------------------------------

def inst_curves(result, *, bins, chips):
    """Profiles of fig:inst: each star field and their combination (solid), the
    model PSF per focus (dashed), the camera distortion (dot-dash).

    Returns
    -------
    list of dict
        ``label``, ``table`` (radial profile), ``dash``; see
        :func:`dashboard.plots.profile`.
    """
    curves = []
    fields = list(result.stars)
    if len(result.params.star_fields) > 1:
        combined = star_table(result, "combined")
        curves.append({"label": f"stars {combined_label(result)}",
                       "table": profile_table(combined, bins=bins, chips=chips, mask=good_stars(combined))})
    for name in fields:
        t = result.stars[name]
        curves.append({"label": f"stars {name}", "table": profile_table(t, bins=bins, chips=chips,
                                                                         mask=good_stars(t))})
    for label, t in result.model_psf.items():
        mask = np.asarray(t["flags"]) == 0 if "flags" in t.colnames else None
        curves.append({"label": f"model PSF {label}", "table": profile_table(t, bins=bins, chips=chips, mask=mask),
                       "dash": "dashed"})
    curves.append({"label": "camera distortion e^phi", "table": profile_table(result.distortion, bins=bins,
                                                                              chips=chips),
                   "dash": "dotdash", "color": "#000000", "errors": False})
    return curves


# --- galaxies ---------------------------------------------------------------------

def galaxy_masks(galaxies, *, small_range, large_min, e_max, stage="raw"):
    """Small and large subsamples (:func:`ksbcore.diagnostics.subsample_masks`)
    with the ``e < e_max`` cut on ``stage``'s ellipticity, good raw moments only."""
    suffix = STAGE_SUFFIX[stage]
    e = np.hypot(np.asarray(galaxies["e1" + suffix], float), np.asarray(galaxies["e2" + suffix], float))
    masks = diagnostics.subsample_masks(np.asarray(galaxies["dprime"], float), e, small_range=small_range,
                                        large_min=large_min, e_max=e_max)
    ok = (np.asarray(galaxies["flags"]) & fl.BAD_MOMENTS) == 0
    return {k: v & ok for k, v in masks.items()}


def galaxy_curves(result, sample, *, bins, chips, small_range, large_min, e_max):
    """Profiles of fig:er_small / fig:er_large: the raw galaxies of one size
    subsample, the combined stars (d = 0 limit), the camera distortion
    (d -> inf limit) and the eq:comb prediction for the same galaxies (the
    pipeline's ``e1_comb, e2_comb`` columns)."""
    g = result.galaxies
    mask = galaxy_masks(g, small_range=small_range, large_min=large_min, e_max=e_max)[sample]
    stars = star_table(result, "combined")
    return [
        {"label": f"{sample} galaxies (raw), n = {int(np.sum(mask & _chips_mask(g, chips)))}",
         "table": profile_table(g, bins=bins, chips=chips, mask=mask)},
        {"label": f"stars {combined_label(result)}", "table": profile_table(stars, bins=bins, chips=chips,
                                                                           mask=good_stars(stars)),
         "errors": False},
        {"label": "camera distortion e^phi", "table": profile_table(result.distortion, bins=bins, chips=chips),
         "dash": "dotdash", "color": "#000000", "errors": False},
        {"label": "model eq:comb", "table": profile_table(g, "e1_comb", "e2_comb", bins=bins, chips=chips,
                                                          mask=mask),
         "dash": "dashed", "errors": False},
    ]


def correction_curves(result, sample, *, bins, chips, small_range, large_min, e_max, stages):
    """Profiles of fig:correction_small / _large: one subsample at each stage.

    The size cut is on the raw observed d'; the ``e < e_max`` cut on each
    stage's own ellipticity (section "Strip").  Stages not in ``stages`` give
    an empty curve (so the plot keeps its layers and updates in place).
    """
    g = result.galaxies
    curves = []
    for stage, suffix in STAGE_SUFFIX.items():
        if stage in stages and "e1" + suffix in g.colnames:
            mask = galaxy_masks(g, small_range=small_range, large_min=large_min, e_max=e_max, stage=stage)[sample]
            table = profile_table(g, "e1" + suffix, "e2" + suffix, bins=bins, chips=chips, mask=mask)
        else:
            table = None
        curves.append({"label": STAGE_LABELS[stage], "table": table, "errors": stage == "d,a,i"
                       or (stage == stages[-1] if stages else False)})
    return curves


# --- tab:stats ----------------------------------------------------------------

def stats_frame(stats):
    """tab:stats as a DataFrame for display, each mean beside the paper's
    (:func:`ksbcore.reference.stats_beside_paper`)."""
    import pandas as pd

    from ksbcore.reference import BESIDE_PAPER_COLUMNS, stats_beside_paper

    return pd.DataFrame(stats_beside_paper(stats), columns=list(BESIDE_PAPER_COLUMNS))


def stats_ecsv(stats):
    """tab:stats as ECSV text (the same as ``ksbcore run`` writes)."""
    buf = io.StringIO()
    stats.write(buf, format="ascii.ecsv")
    return buf.getvalue()


def stats_latex(stats):
    """tab:stats as a LaTeX (AASTeX deluxetable) table, as in the paper."""
    rows = []
    for row in stats:
        cells = [str(row["sample"]), str(row["corrections"]), str(int(row["n"]))]
        for c in ("e1r", "e2r", "e1", "e2"):
            cells.append(f"${row[c]:+.3f} \\pm {row[c + '_err']:.3f}$" if np.isfinite(row[c]) else "")
        cells.append(f"{row['sigma_e']:.2f}" if np.isfinite(row["sigma_e"]) else "")
        rows.append(" & ".join(cells) + r" \\")
    head = ["Sample", "Corrections", "$N$", r"$\langle \epsilon_1^r \rangle$", r"$\langle \epsilon_2^r \rangle$",
            r"$\langle \epsilon_1 \rangle$", r"$\langle \epsilon_2 \rangle$", r"$\sigma_\epsilon$"]
    return "\n".join([
        r"\begin{deluxetable}{llrrrrrr}",
        r"\tablecaption{Effect of Corrections on Chip-Averaged Ellipticities (ksbcore)\label{tab:stats}}",
        r"\tablehead{" + " & ".join(rf"\colhead{{{h}}}" for h in head) + "}",
        r"\startdata",
        *rows,
        r"\enddata",
        r"\tablecomments{Errors are standard errors of the mean over objects; "
        r"$\sigma_\epsilon^2 = \langle \epsilon^2 \rangle / 2$.}",
        r"\end{deluxetable}",
        "",
    ])


# --- PSF QA -----------------------------------------------------------------------

def residual_tables(model, k=5, rng=0):
    """Residuals (star - model) of the fitted stars and k-fold held-out residuals.

    Returns
    -------
    fit, heldout : Table
        :meth:`ksbcore.psffield.PSFFieldModel.residuals` and
        :meth:`~ksbcore.psffield.PSFFieldModel.cross_validate` rows of the
        stars used in the fit (``mag`` among them when the star table has it).
    """
    fit = model.residuals()
    try:
        held = model.cross_validate(k, rng)
    except Exception:  # too few stars for k folds at this order: show none
        held = fit[:0].copy()
        held["fold"] = np.zeros(0, int)
    out = []
    for table in (fit, held):
        used = np.asarray(table["used"], bool) if len(table) else np.zeros(0, bool)
        out.append(table[used])
    return tuple(out)


def order_scan(fit_model, orders):
    """RMS residual |e| of the fitted and of held-out stars against fit order.

    Parameters
    ----------
    fit_model : callable
        ``fit_model(order) -> PSFFieldModel`` (the cached pipeline fit).
    orders : iterable of int

    Returns
    -------
    Table
        ``order, rms_fit, rms_heldout, rms_heldout_err`` (dimensionless);
        NaN for orders that cannot be fitted.
    """
    rows = []
    for order in orders:
        try:
            fit, held = residual_tables(fit_model(order))
        except Exception:
            rows.append((order, np.nan, np.nan, np.nan))
            continue
        r_fit = np.hypot(np.asarray(fit["de1"], float), np.asarray(fit["de2"], float))
        r_held = np.hypot(np.asarray(held["de1"], float), np.asarray(held["de2"], float))
        r_fit, r_held = r_fit[np.isfinite(r_fit)], r_held[np.isfinite(r_held)]
        rms_fit = np.sqrt(np.mean(r_fit**2)) if r_fit.size else np.nan
        rms_held = np.sqrt(np.mean(r_held**2)) if r_held.size else np.nan
        # error of an rms from n values: rms / sqrt(2 n)
        err = rms_held / np.sqrt(2 * r_held.size) if r_held.size else np.nan
        rows.append((order, rms_fit, rms_held, err))
    return Table(rows=rows or None, names=("order", "rms_fit", "rms_heldout", "rms_heldout_err"),
                 dtype=(int, float, float, float))


_RESIDUALS = {}


def cached_residuals(model):
    """:func:`residual_tables` of the last few PSF models (keyed on the model
    object, which the pipeline caches on its parameters)."""
    key = id(model)
    hit = _RESIDUALS.get(key)
    if hit is None or hit[0] is not model:
        if len(_RESIDUALS) >= _ORDER_SCANS_KEPT:
            _RESIDUALS.pop(next(iter(_RESIDUALS)))
        hit = _RESIDUALS[key] = (model, residual_tables(model))
    return hit[1]


_ORDER_SCANS = {}
_ORDER_SCANS_KEPT = 16  # PSF settings whose order scan is kept per process


def cached_order_scan(key, fit_model, orders):
    """:func:`order_scan`, memoised per process on a small key (the PSF
    parameters other than the fit order), the oldest forgotten first."""
    if key not in _ORDER_SCANS:
        if len(_ORDER_SCANS) >= _ORDER_SCANS_KEPT:
            _ORDER_SCANS.pop(next(iter(_ORDER_SCANS)))
        _ORDER_SCANS[key] = order_scan(fit_model, orders)
    return _ORDER_SCANS[key]


def stamps(images, table, rows, half=10):
    """Cut-outs ``(2 half + 1)^2`` px around selected stars.

    Parameters
    ----------
    images : dict of int -> ChipImage
        The star field's images.
    table : Table
        The star table (``chip, x, y``).
    rows : sequence of int
        Selected rows of ``table``.

    Returns
    -------
    list of 2-D arrays
        NaN outside the chip.
    """
    out = []
    for row in list(rows):
        chip = int(table["chip"][row])
        data = images[chip].data
        cx, cy = int(round(float(table["x"][row]))), int(round(float(table["y"][row])))
        stamp = np.full((2 * half + 1, 2 * half + 1), np.nan)
        y0, x0 = cy - half, cx - half
        ys, xs = slice(max(0, y0), min(data.shape[0], y0 + 2 * half + 1)), slice(max(0, x0), min(data.shape[1], x0 + 2 * half + 1))
        stamp[ys.start - y0:ys.stop - y0, xs.start - x0:xs.stop - x0] = data[ys, xs]
        out.append(stamp)
    return out


def selection_table(table, rows, psf_there):
    """Moments of the selected stars and the fitted PSF at their positions.

    Parameters
    ----------
    table : Table
        Star table (``chip, x, y`` and measured shape columns).
    rows : sequence of int
    psf_there : Table
        The fitted PSF evaluated at those stars (``g, e1, e2``).
    """
    import pandas as pd

    rows = list(rows)
    frame = {"row": rows, "chip": [int(table["chip"][r]) for r in rows],
             "x": [round(float(table["x"][r]), 1) for r in rows], "y": [round(float(table["y"][r]), 1) for r in rows]}
    for col in ("mag", "d2", "e1", "e2", "e1_da", "e2_da"):
        if col in table.colnames:
            frame[col] = [round(float(table[col][r]), 4) for r in rows]
    frame["flags"] = [fl.explain(int(table["flags"][r])) if "flags" in table.colnames else "" for r in rows]
    for col in ("g", "e1", "e2"):
        frame[f"model {col}"] = [round(float(v), 4) for v in np.asarray(psf_there[col])] if len(rows) else []
    return pd.DataFrame(frame)


# --- fig:errors -------------------------------------------------------------------

#: Where the paper puts the PSF of its validity simulation: chip 2, pixel (100, 100).
VALIDITY_POSITION = (2, 100.0, 100.0)
VALIDITY_SIZES = (1.0, 1.5, 2.0, 2.5, 3.0, 4.0)  # px, galaxy sizes d (paper: 1 < d < 4)
VALIDITY_ELLIPTICITIES = tuple(np.round(np.linspace(0.0, 0.8, 9), 3))
VALIDITY_SCALE = 0.1  # WFPC2 px per fine pixel: 10x oversampled, as the paper
_VALIDITY_CACHE = {}


def optics_available():
    """Whether the GalSim optics model (the ``sim`` extra) is installed."""
    try:
        import galsim  # noqa: F401
    except ImportError:
        return False
    return True


def validity_psf(kind, psf_model=None, focus_um=-1.5):
    """The PSF of the validity simulation (section "validity").

    Parameters
    ----------
    kind : {"optics", "gaussian"}
        "optics": the WFPC2 optical PSF (:func:`ksbcore.simulate.optics.wfpc2_psf`,
        Tiny Tim's numbers) at chip 2, pixel (100, 100), drawn 10x oversampled
        without pixel response, as the paper's Tiny Tim PSF; needs GalSim.
        "gaussian": a Gaussian with the fitted PSF model's unweighted moments
        there (``psf_model`` required); the method is exact for it, so the
        errors are only numerical.

    Returns
    -------
    ndarray or tuple
        The oversampled image, or ``(p11, p12, p22)`` (pixels^2).
    """
    chip, x, y = VALIDITY_POSITION
    if kind == "optics":
        from ksbcore.simulate import optics

        size = int(round(16 / VALIDITY_SCALE)) + 1
        profile = optics.wfpc2_psf(chip, x, y, focus_um=focus_um)
        return profile.drawImage(nx=size, ny=size, scale=VALIDITY_SCALE, method="no_pixel").array
    there = psf_model.evaluate(chip, x, y)
    return tuple(float(there[c][0]) for c in ("p11", "p12", "p22"))


def validity_table(kind, *, omega_star, omega_min, method, psf_model=None):
    """fig:errors for one PSF: :func:`ksbcore.diagnostics.validity_errors`,
    cached per process on (kind, the PSF moments or optics position,
    omega_star, omega_min, method)."""
    psf = validity_psf(kind, psf_model)
    key = (kind, psf if kind == "gaussian" else VALIDITY_POSITION, float(omega_star), float(omega_min), method)
    if key not in _VALIDITY_CACHE:
        _VALIDITY_CACHE[key] = diagnostics.validity_errors(
            psf, sizes=VALIDITY_SIZES, ellipticities=VALIDITY_ELLIPTICITIES, scale=VALIDITY_SCALE,
            omega_star=omega_star, omega_min=omega_min, method=method)
    return _VALIDITY_CACHE[key]
