"""Compute-for-display: the small tables each view plots, from a pipeline Result.

A thin driver over ksbcore (:mod:`ksbcore.diagnostics` profiles,
:func:`ksbcore.products.stage_subsamples`, :func:`ksbcore.selection.used_for_psf`,
:mod:`ksbcore.psf_quality`; the validity simulation is :mod:`ksbcore.validity`)
and the pipeline's tables: no physics is implemented here, only selection of
rows by chip and calls.  Every function is pure
(results and settings in, tables out) so the unit tests can check the plotted
numbers without a browser.

Galaxy stages are named as in tab:stats: ``"raw"`` (suffix ``""``), ``"d"``,
``"d,a"``, ``"d,a,i"`` (column suffixes of :data:`STAGE_SUFFIX`).
"""

import functools
import io

import numpy as np
import pandas as pd
from astropy.table import vstack

from ksbcore import diagnostics, instrument, psf_quality
from ksbcore.cache import LRUCache
from ksbcore import flags as fl
from ksbcore.products import stage_subsamples
from ksbcore.reference import BESIDE_PAPER_COLUMNS, stats_beside_paper
from ksbcore.selection import used_for_psf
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
        self.instrument = pipeline.instrument

    distortion = _piece("distortion_grid")
    stars = _piece("stars")
    psf_grid = _piece("psf_grid")
    model_psf_by_focus = _piece("model_psf_by_focus")
    fitted_psf = _piece("fitted_psf")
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


def _chips_mask(table, chips):
    return np.isin(np.asarray(table["chip"]), list(chips))


def profile_table(table, e1="e1", e2="e2", *, bins, chips, instrument, mask=None):
    """Radial profile (:func:`ksbcore.diagnostics.radial_profile`) of the rows
    of ``table`` on ``chips`` (and ``mask``), about each chip's centre, out to
    the corner of the instrument's science chips."""
    rmax = instrument.corner_radius(instrument.science_chips)
    if table is None or len(table) == 0:
        return diagnostics.radial_profile(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), bins=bins, rmax=rmax,
                                          center=(np.zeros(0), np.zeros(0)))
    use = _chips_mask(table, chips)
    if mask is not None:
        use &= np.asarray(mask, bool)
    return diagnostics.radial_profile(np.asarray(table["x"])[use], np.asarray(table["y"])[use],
                                      np.asarray(table[e1])[use], np.asarray(table[e2])[use], bins=bins, rmax=rmax,
                                      center=instrument.centers(np.asarray(table["chip"])[use]))


def _profiles(result, bins, chips):
    """:func:`profile_table` with the result's instrument, ``bins`` and ``chips`` (a
    :class:`LazyResult` holds its instrument; a pipeline Result names it in its meta)."""
    camera = getattr(result, "instrument", None) or instrument.get(result.meta["instrument"])
    return functools.partial(profile_table, bins=bins, chips=chips, instrument=camera)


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
    profile = _profiles(result, bins, chips)
    curves = []
    fields = list(result.stars)
    if len(result.params.star_fields) > 1:
        combined = star_table(result, "combined")
        curves.append({"label": f"stars {combined_label(result)}",
                       "table": profile(combined, mask=used_for_psf(combined))})
    for name in fields:
        t = result.stars[name]
        curves.append({"label": f"stars {name}", "table": profile(t, mask=used_for_psf(t))})
    for label, t in result.model_psf_by_focus.items():
        mask = np.asarray(t["flags"]) == 0 if "flags" in t.colnames else None
        curves.append({"label": f"model PSF {label}", "table": profile(t, mask=mask), "dash": "dashed"})
    curves.append({"label": "camera distortion e^phi", "table": profile(result.distortion),
                   "dash": "dotdash", "color": "#000000", "errors": False})
    return curves


# --- galaxies ---------------------------------------------------------------------

def galaxy_curves(result, sample, *, bins, chips, small_range, large_min, e_max):
    """Profiles of fig:er_small / fig:er_large: the raw galaxies of one size
    subsample, the combined stars (d = 0 limit), the camera distortion
    (d -> inf limit) and the eq:comb prediction for the same galaxies (the
    pipeline's ``e1_comb, e2_comb`` columns)."""
    profile = _profiles(result, bins, chips)
    g = result.galaxies
    mask = stage_subsamples(g, small_range=small_range, large_min=large_min, e_max=e_max)[sample]
    stars = star_table(result, "combined")
    return [
        {"label": f"{sample} galaxies (raw), n = {int(np.sum(mask & _chips_mask(g, chips)))}",
         "table": profile(g, mask=mask)},
        {"label": f"stars {combined_label(result)}", "table": profile(stars, mask=used_for_psf(stars)),
         "errors": False},
        {"label": "camera distortion e^phi", "table": profile(result.distortion),
         "dash": "dotdash", "color": "#000000", "errors": False},
        {"label": "model eq:comb", "table": profile(g, "e1_comb", "e2_comb", mask=mask),
         "dash": "dashed", "errors": False},
    ]


def correction_curves(result, sample, *, bins, chips, small_range, large_min, e_max, stages):
    """Profiles of fig:correction_small / _large: one subsample at each stage.

    The size cut is on the raw observed d'; the ``e < e_max`` cut on each
    stage's own ellipticity (section "Strip").  Stages not in ``stages`` give
    an empty curve (so the plot keeps its layers and updates in place).
    """
    profile = _profiles(result, bins, chips)
    g = result.galaxies
    curves = []
    for stage, suffix in STAGE_SUFFIX.items():
        if stage in stages and "e1" + suffix in g.colnames:
            mask = stage_subsamples(g, stage, small_range=small_range, large_min=large_min, e_max=e_max)[sample]
            table = profile(g, "e1" + suffix, "e2" + suffix, mask=mask)
        else:
            table = None
        curves.append({"label": STAGE_LABELS[stage], "table": table, "errors": stage == "d,a,i"
                       or (stage == stages[-1] if stages else False)})
    return curves


# --- tab:stats ----------------------------------------------------------------

def stats_frame(stats):
    """tab:stats as a DataFrame for display, each mean beside the paper's
    (:func:`ksbcore.reference.stats_beside_paper`)."""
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

#: PSF models and PSF settings whose QA tables are kept per process (the least recently used go).
_QA_KEPT = 16
# thread-safe: the background warm-up (dashboard.warmup) and the sessions share them
_RESIDUALS = LRUCache(_QA_KEPT)
_ORDER_SCANS = LRUCache(_QA_KEPT)


def cached_residuals(model):
    """:func:`ksbcore.psf_quality.residual_tables` of the last few PSF models (keyed on the model
    object, which the pipeline caches on its parameters; the entry holds the model, so its
    ``id`` is not reused while it is kept)."""
    return _RESIDUALS.get(id(model), lambda: (model, psf_quality.residual_tables(model)))[1]


def cached_order_scan(key, fit_model, orders):
    """:func:`ksbcore.psf_quality.order_scan`, memoised per process on a small key (the PSF
    parameters other than the fit order), the least recently used forgotten first."""
    return _ORDER_SCANS.get(key, lambda: psf_quality.order_scan(fit_model, orders))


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
