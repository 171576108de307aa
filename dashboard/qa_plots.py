"""Plots of the PSF-model QA (ksbcore.psfqa, ksbcore.rho) and of the per-method shear bias.

Pure functions, tables in, HoloViews objects (or a DataFrame, or the columns a
plain Bokeh figure draws: :func:`rho_points` for :class:`dashboard.figures.RhoFigure`)
out, with the same layers whatever the data so that a ``hv.DynamicMap`` on them
updates in place (:mod:`dashboard.plots`).  Every number comes from ksbcore; the only
arithmetic here lays stamps side by side and scales them by the fitted flux
for display.
"""

import holoviews as hv
import numpy as np
import pandas as pd

from ksbcore.psfqa import STAMP_HALF

from .plots import PALETTE, named

#: The models' display names and colours (one per model, the same in every QA plot).
MODEL_LABELS = {"moment": "moment model (polynomial of PSF moments)", "pixel": "pixel model (effective PSF)"}
MODEL_COLORS = {"moment": PALETTE[0], "pixel": PALETTE[1]}
#: Stamps drawn side by side at most.
MAX_STAMPS = 6
_SIDE = 2 * STAMP_HALF + 1
_STAMP_PX = 68  # screen px per stamp: six side by side fit a 1024 px window beside the sidebar


def rho_points(table, rho, which):
    """The points of rho_n (xi_+) against separation of one PSF-field model.

    Parameters
    ----------
    table : astropy.table.Table or None
        :func:`ksbcore.psfqa.model_rho` rows (``model, rho, r_nom, r_min,
        r_max, npairs, xip, xip_err``); None: no points.
    rho : int
        1 ... 5.
    which : str
        The model (:data:`ksbcore.psfqa.MODELS`).

    Returns
    -------
    dict of ndarray
        ``r`` (the bin's nominal separation, px), ``xip`` and its 1-sigma
        ``err`` (0 where unknown), the bin's ``r_min, r_max`` (px) and its star
        pairs ``npairs``: the bins with a finite value.
    """
    names = ("r", "xip", "err", "r_min", "r_max", "npairs")
    if table is None or not len(table):
        return {k: np.zeros(0) for k in names}
    rows = table[(np.asarray(table["model"]) == which) & (np.asarray(table["rho"]) == rho)]
    xip = np.asarray(rows["xip"], float)
    keep = np.isfinite(xip)
    return {"r": np.asarray(rows["r_nom"], float)[keep], "xip": xip[keep],
            "err": np.nan_to_num(np.asarray(rows["xip_err"], float))[keep],
            "r_min": np.asarray(rows["r_min"], float)[keep], "r_max": np.asarray(rows["r_max"], float)[keep],
            "npairs": np.asarray(rows["npairs"], float)[keep]}


def stamp_strip(stamps, scale):
    """Stamps side by side (``data[y, x]``, y up; at most MAX_STAMPS, each divided by its scale), 0 where none."""
    strip = np.zeros((_SIDE, MAX_STAMPS * _SIDE))
    for k, (stamp, s) in enumerate(list(zip(stamps, scale))[:MAX_STAMPS]):
        stamp = np.asarray(stamp, float)
        if stamp.shape == (_SIDE, _SIDE) and np.isfinite(s) and s > 0:
            strip[:, k * _SIDE:(k + 1) * _SIDE] = np.nan_to_num(stamp / s)
    return strip


def stamp_rows(table, *, title, name):
    """Star, model and star minus model of selected stars, each divided by the star's fitted flux.

    Parameters
    ----------
    table : astropy.table.Table or None
        :func:`ksbcore.psfqa.star_stamps` rows (``star, model, residual,
        flux``); at most the first :data:`MAX_STAMPS` drawn.

    Returns
    -------
    hv.Layout
        Three images of ``2 STAMP_HALF + 1`` rows and ``MAX_STAMPS`` stamps
        side by side (Bokeh names ``<name>_star``, ``<name>_model``,
        ``<name>_residual``): star and model on one colour scale, the
        residual on a diverging one symmetric about 0.
    """
    n = 0 if table is None else len(table)
    flux = np.asarray(table["flux"], float) if n else np.zeros(0)
    parts = {kind: stamp_strip(np.asarray(table[kind]) if n else [], flux) for kind in ("star", "model", "residual")}
    peak = max(float(np.max(parts["star"])), float(np.max(parts["model"])), 1e-12)
    spread = max(float(np.max(np.abs(parts["residual"]))), 1e-12)
    bounds = (-0.5, -0.5, MAX_STAMPS * _SIDE - 0.5, _SIDE - 0.5)
    vdim = hv.Dimension("f", label="flux per pixel / star flux")
    images = []
    for kind, label in (("star", "star"), ("model", "model"), ("residual", "star - model")):
        # hv.Image's first row is the top: flip so that the stamps show y up, as the chip
        image = hv.Image(parts[kind][::-1], bounds=bounds, kdims=["column", "row"], vdims=vdim).opts(
            cmap="RdBu_r" if kind == "residual" else "viridis",
            clim=(-spread, spread) if kind == "residual" else (0.0, peak), colorbar=True,
            frame_width=MAX_STAMPS * _STAMP_PX, frame_height=_STAMP_PX, yaxis=None, xaxis=None, title=f"{title}: {label}", hooks=[named(f"{name}_{kind}")], fontsize={"title": 9})
        images.append(image)
    return hv.Layout(images).cols(1).opts(shared_axes=False)


def chip_strip(table, chips):
    """The chips' mean residual stamps side by side (``data[y, x]``, y up), 0 for a chip without one."""
    strip = np.zeros((_SIDE, max(len(chips), 1) * _SIDE))
    rows = {} if table is None else {int(r["chip"]): r for r in table}
    for k, c in enumerate(chips):
        if c in rows:
            strip[:, k * _SIDE:(k + 1) * _SIDE] = np.nan_to_num(np.asarray(rows[c]["residual"], float))
    return strip


def chip_residual_strip(table, chips, *, title, name):
    """The mean normalised residual image of each chip side by side (diverging colours).

    Parameters
    ----------
    table : astropy.table.Table or None
        :func:`ksbcore.psfqa.chip_residuals` (``chip, n, residual``).
    chips : sequence of int
        The chips, in drawing order (a chip without a row is 0).

    Returns
    -------
    hv.Image
        ``2 STAMP_HALF + 1`` rows, one stamp per chip (Bokeh name ``name``).
    """
    chips = list(chips)
    strip = chip_strip(table, chips)
    rows = {} if table is None else {int(r["chip"]): r for r in table}
    spread = max(float(np.max(np.abs(strip))), 1e-12)
    label = ", ".join(f"chip {c} ({int(rows[c]['n'])} stars)" if c in rows else f"chip {c} (none)" for c in chips)
    return hv.Image(strip[::-1], bounds=(-0.5, -0.5, strip.shape[1] - 0.5, _SIDE - 0.5), kdims=["column", "row"],
                    vdims=hv.Dimension("r", label="mean (star - model) / flux per pixel")).opts(
        cmap="RdBu_r", clim=(-spread, spread), colorbar=True, frame_width=max(len(chips), 1) * 2 * _STAMP_PX,
        frame_height=2 * _STAMP_PX, yaxis=None, xlabel=label, title=title,
        hooks=[named(name)], fontsize={"title": 9, "xlabel": 8})


def bias_frame(table):
    """The m, c table per method (:func:`ksbcore.method_bias.method_bias`) for display."""
    if table is None or not len(table):
        return pd.DataFrame({"method": []})
    return pd.DataFrame({
        "method": [str(m) for m in table["method"]],
        "galaxies": [int(v) for v in table["n_galaxies"]],
        "chips": [int(v) for v in table["n_chips"]],
        "m": [f"{m:+.4f} ± {e:.4f}" for m, e in zip(table["m"], table["m_err"])],
        "c1": [f"{m:+.5f} ± {e:.5f}" for m, e in zip(table["c1"], table["c1_err"])],
        "c2": [f"{m:+.5f} ± {e:.5f}" for m, e in zip(table["c2"], table["c2_err"])],
        "chi2 / dof": [f"{c:.1f} / {d}" for c, d in zip(table["chi2"], table["dof"])],
    })
