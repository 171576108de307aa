"""The pure per-pointing work: a pointing's images and catalogue to its
corrected catalogue, every stage kept.

:func:`process_pointing` (= :func:`measure_pointing` then
:func:`correct_pointing`) is a function of its arguments only (one
pointing's images, catalogue, the fitted PSF model and :class:`Params`): no
cache, no files, no global state, so pointings can be mapped over a dask
cluster as they are.  The correction method is a strategy
(:func:`ksbcore.strategies.get`); the stages are :class:`ksbcore.vocabulary.Stage`;
the camera (chip centres, distortion) is an :class:`ksbcore.instrument.Instrument`
(default WFPC2).

Conventions (pixels, e, rotated e): :mod:`ksbcore.conventions`.
"""

import numpy as np
from astropy.table import Table

from . import diagnostics as dg
from . import flags as F
from . import strategies
from .noise_bias import NOISE_BIAS_COLUMNS, in_effect
from .params import DISTORTION_NONE
from .selection_response import RAW_SPINORS
from .vocabulary import Stage
from .wfpc2 import WFPC2

__all__ = ["galaxy_omega", "measure_pointing", "correct_pointing", "process_pointing", "positions",
           "camera_phi", "psf_at", "with_rotated"]


def positions(table):
    """Measured centroid, or the input position where there is none."""
    x, y = np.asarray(table["x"], float), np.asarray(table["y"], float)
    if "x_input" in table.colnames:
        x = np.where(np.isfinite(x), x, np.asarray(table["x_input"], float))
        y = np.where(np.isfinite(y), y, np.asarray(table["y_input"], float))
    return x, y


def camera_phi(chip, x, y, distortion, instrument=WFPC2):
    """Camera distortion matrix (eq:phi_def) of the instrument's solution
    ``distortion`` at the objects, or None for "none"; NaN-free: objects
    without a position get phi = 0 (they are flagged)."""
    if distortion == DISTORTION_NONE:
        return None
    phi = instrument.distortion_matrix(np.asarray(chip, int), x, y, distortion)
    return np.where(np.isfinite(phi), phi, 0.0)


def with_rotated(table, suffix="", instrument=WFPC2):
    """Add ``e1r<suffix>, e2r<suffix>`` (about each object's chip centre) from
    ``e1<suffix>, e2<suffix>``, in place."""
    e1r, e2r = dg.rotate_ellipticity(table["e1" + suffix], table["e2" + suffix], *positions(table),
                                     instrument.centers(table["chip"])) if len(table) else (np.zeros(0), np.zeros(0))
    table["e1r" + suffix], table["e2r" + suffix] = e1r, e2r
    return table


def galaxy_omega(catalogue, params):
    """Galaxy weight widths of the weight rule (pixels): ``max(omega_min,
    sqrt(A/pi))`` (section "w_choice") or ``omega_fixed``."""
    if params.weight_rule == "fixed":
        return np.full(len(catalogue), float(params.omega_fixed))
    area = catalogue["area"] if "area" in catalogue.colnames else np.full(len(catalogue), np.nan)
    return dg.weight_rule_rrg(area, params.omega_min)


def measure_pointing(images, catalogue, params, psf_model=None):
    """Measured moments of one pointing's galaxies (pure): the method's
    measurement (:meth:`ksbcore.strategies.CorrectionStrategy.measure`).

    Parameters
    ----------
    images : dict of int -> ChipImage or 2-D array
    catalogue : Table
        ``x, y`` (0-based pixels), ``chip``, optional ``area`` (pixels^2),
        ``id``, ``mag``.
    params : Params
        The weight-rule parameters and ``method`` are used.
    psf_model : PSFField or None
        For a method that measures through the PSF model only.

    Returns
    -------
    Table
        :func:`ksbcore.moments.measure_moments` columns plus ``chip``,
        ``noise`` (pixel rms), ``dprime = sqrt(d2)`` (pixels), in catalogue order.
    """
    # the noise-bias columns are measured only where the option is on (method "exact")
    options = {"noise_bias": in_effect(params)} if in_effect(params) != "none" else {}
    table = strategies.get(params.method).measure(images, catalogue, galaxy_omega(catalogue, params),
                                                  "galaxy catalogue", psf_model=psf_model, **options)
    with np.errstate(invalid="ignore"):  # NaN for a non-positive d2 (flagged)
        table["dprime"] = np.sqrt(np.asarray(table["d2"], float))
    return table


def psf_at(psf_model, chip, x, y):
    """The PSF model at the objects, a ``psf_moments``-like table; rows the
    model cannot evaluate carry ``PSF_INVALID``."""
    psf = psf_model.evaluate(np.asarray(chip, int), x, y)
    if "flags" not in psf.colnames:
        psf["flags"] = np.zeros(len(psf), np.int64)
    bad = ~np.isfinite(np.asarray(psf["p11"], float))
    psf["flags"] = np.asarray(psf["flags"], np.int64) | np.where(bad, F.PSF_INVALID, 0)
    return psf


def correct_pointing(moments, psf_model, params, stages="dai", instrument=WFPC2):
    """Correct measured moments for camera distortion, PSF anisotropy and
    isotropic PSF, keeping every stage (pure).

    Parameters
    ----------
    moments : Table
        :func:`measure_pointing` output (or any ``measure_moments`` table with
        ``chip``).
    psf_model : PSFFieldModel
        Fitted PSF model (:meth:`ksbcore.pipeline.Pipeline.fitted_psf`).
    params : Params
        ``distortion`` and ``method`` (the strategy, :mod:`ksbcore.strategies`) are used.
    stages : str
        "dai" (galaxies) or "da" (stars corrected as galaxies).
    instrument : ksbcore.instrument.Instrument
        The camera (distortion solutions, chip centres).

    Returns
    -------
    Table
        One row per object, in order: ``chip, x, y, omega, flux, d2, dprime``
        (and ``omega_t``, the intrinsic weight width, for ``method="exact"``),
        raw ``e1, e2`` (and, measured with ``noise_bias``, ``e1_noise_bias,
        e2_noise_bias, G_noise_bias``: :mod:`ksbcore.noise_bias`; with
        ``"renoise_selection"`` the raw spinors ``lam, mu1, mu2, nu1, nu2``);
        per stage ``e1_d, e2_d``, ``e1_da, e2_da``, ``e1_dai, e2_dai``, each with ``e1r*, e2r*``; ``omega_g`` and the
        final stage's ``d2_final, lam_final, mu1_final, mu2_final, nu1_final,
        nu2_final`` (for the shear susceptibility, eq:epsilon_gamma); the PSF
        model at the object ``psf_g, psf_e1, psf_e2`` (unweighted,
        eq:pij_decomp); camera ``ephi1, ephi2`` (eq:epsilon_phi); the eq:comb
        prediction ``e1_comb, e2_comb`` for the object's d' with ``e* = e^p +
        e^phi``; ``flags`` (measurement | PSF | correction bits).
    """
    x, y = positions(moments)
    chip = np.asarray(moments["chip"], int)
    psf = psf_at(psf_model, chip, x, y)
    phi = camera_phi(chip, x, y, params.distortion, instrument)
    corrected = strategies.get(params.method).correct(moments, psf, phi, stages)
    if phi is None:
        phi = np.zeros((len(x), 2, 2))
    out = Table()
    # the selection response needs the raw spinors of the galaxies the corrections skip (ksbcore.shear)
    raw_spinors = RAW_SPINORS if in_effect(params) == "renoise_selection" else ()
    for col in ("id", "chip", "x", "y", "x_input", "y_input", "omega", "flux", "flux_err", "mag", "area",
                "d2", "dprime", "sky", "noise", "e1", "e2", "e1_err", "e2_err", "omega_t", *NOISE_BIAS_COLUMNS,
                *raw_spinors):
        if col in moments.colnames:
            out[col] = moments[col]
    if "dprime" not in out.colnames:
        with np.errstate(invalid="ignore"):  # NaN for flagged objects (d2 NaN or not positive)
            out["dprime"] = np.sqrt(np.asarray(moments["d2"], float))
    flags = np.asarray(moments["flags"], np.int64) | np.asarray(psf["flags"], np.int64)
    last = None
    for stage, table in corrected.items():
        out["e1" + stage.suffix] = table["e1"]
        out["e2" + stage.suffix] = table["e2"]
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
    for stage in (Stage.RAW, *corrected):
        with_rotated(out, stage.suffix, instrument)
    return out


def process_pointing(images, catalogue, psf_model, params, instrument=WFPC2):
    """One pointing from images and catalogue to the corrected catalogue
    (every stage): :func:`measure_pointing` then :func:`correct_pointing`.
    A pure function of its arguments (map it over pointings as you like)."""
    return correct_pointing(measure_pointing(images, catalogue, params, psf_model), psf_model, params,
                            instrument=instrument)

