"""The result tables of a run, as pure functions of the pipeline's intermediates.

:class:`Result` holds everything one run produces; the functions below make
its tables (grids of the camera distortion and of the PSF model, the
model-PSF stars, the galaxy subsamples, the radial profiles).  tab:stats is
:func:`ksbcore.diagnostics.stats_table`, the shear per pointing and chip
:func:`ksbcore.shear.shear_table`.  Conventions: :mod:`ksbcore.conventions`.
"""

import dataclasses

import numpy as np
from astropy.table import Table, vstack

from . import diagnostics as dg
from . import flags as F
from .params import Params
from .pointing import camera_phi, positions, psf_at, with_rotated
from .selection import used_for_psf
from .vocabulary import Stage

__all__ = ["Result", "GRID_STEP", "distortion_grid", "psf_grid", "model_psf_table", "with_subsamples",
           "stage_subsamples", "profiles"]

#: Spacing of the grids of the camera-distortion and PSF-model tables, pixels.
GRID_STEP = 50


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
    model_psf_by_focus : dict of str -> Table
        Focus label (e.g. "-1.5um") -> the data set's model-PSF fields (``kind =
        "model_psf"``, e.g. Tiny Tim grids) measured as stars: ``chip, x, y, e1, e2,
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
    fitted_psf : ksbcore.psfmodel.PSFField
        The PSF-field model fitted to the star fields (the per-chip polynomial,
        :class:`ksbcore.psffield.PolynomialPSFField`, for the moment methods).
    """

    params: Params
    distortion: Table
    stars: dict
    psf_grid: Table
    model_psf_by_focus: dict
    galaxies: Table
    stats: Table
    shear: Table
    profiles: dict = dataclasses.field(default_factory=dict)
    meta: dict = dataclasses.field(default_factory=dict)
    fitted_psf: object = None


def _grid(chips, instrument):
    grids = [instrument.chip_grid(c, GRID_STEP) for c in chips]
    chip = np.concatenate([np.full(gx.size, c) for c, (gx, _) in zip(chips, grids)]).astype(int)
    return chip, np.concatenate([g[0] for g in grids]), np.concatenate([g[1] for g in grids])


def distortion_grid(chips, distortion, instrument):
    """Camera distortion ellipticity ``e^phi = 2 gamma`` (eq:epsilon_phi) on a
    grid of every chip of ``chips``: ``chip, x, y, e1, e2, e1r, e2r``
    (zero for ``distortion="none"``)."""
    chip, x, y = _grid(chips, instrument)
    phi = camera_phi(chip, x, y, distortion, instrument)
    phi = np.zeros((len(x), 2, 2)) if phi is None else phi
    table = Table({"chip": chip, "x": x, "y": y, "e1": phi[:, 0, 0] - phi[:, 1, 1],
                   "e2": phi[:, 0, 1] + phi[:, 1, 0]})
    return with_rotated(table, instrument=instrument)


def psf_grid(psf_model, chips, instrument):
    """The fitted PSF on a grid of every chip of ``chips``: ``chip, x, y, g,
    e1, e2, e1r, e2r, flags``."""
    chip, x, y = _grid(chips, instrument)
    psf = psf_at(psf_model, chip, x, y)
    table = Table({"chip": chip, "x": x, "y": y, "g": psf["g"], "e1": psf["e1"], "e2": psf["e2"],
                   "flags": psf["flags"]})
    return with_rotated(table, instrument=instrument)


def model_psf_table(moments, instrument):
    """Model-PSF stars (raw, weighted, as observed): ``chip, x, y, e1, e2, e1r, e2r, flags``."""
    table = Table({"chip": moments["chip"], "x": moments["x"], "y": moments["y"], "e1": moments["e1"],
                   "e2": moments["e2"], "flags": moments["flags"]})
    return with_rotated(table, instrument=instrument)


def with_subsamples(corrected, params):
    """The corrected galaxies with the boolean size subsamples ``small`` (``lo
    < d' < hi``) and ``large`` (``d' > large_min``) of good measurements (no
    :data:`ksbcore.flags.BAD_MOMENTS` bit); a new table sharing the columns."""
    table = corrected.copy(copy_data=False)
    good = (np.asarray(table["flags"]) & F.BAD_MOMENTS) == 0
    masks = dg.subsample_masks(table["dprime"], None, params.small_range, params.large_min, params.e_max)
    table["small"] = masks["small"] & good
    table["large"] = masks["large"] & good
    return table


def stage_subsamples(galaxies, stage=Stage.RAW, *, small_range, large_min, e_max):
    """The small and large galaxies at one correction stage, as tab:stats and the
    profile figures select them: the size cut on the raw observed ``d'``
    (:func:`ksbcore.diagnostics.subsample_masks`), ``|e| < e_max`` on that
    stage's own ellipticity (section "Strip"), good raw moments only (no
    :data:`ksbcore.flags.BAD_MOMENTS` bit).

    Parameters
    ----------
    galaxies : Table
        ``dprime, flags`` and the stage's ``e1<suffix>, e2<suffix>``.
    stage : ksbcore.vocabulary.Stage or str
        Any spelling :meth:`Stage.parse` takes.
    small_range, large_min, e_max
        As :class:`ksbcore.params.Params` (pixels; ``e_max`` dimensionless).

    Returns
    -------
    dict
        ``small`` and ``large`` boolean arrays.
    """
    suffix = Stage.parse(stage).suffix
    e = np.hypot(np.asarray(galaxies["e1" + suffix], float), np.asarray(galaxies["e2" + suffix], float))
    masks = dg.subsample_masks(np.asarray(galaxies["dprime"], float), e, small_range=small_range,
                               large_min=large_min, e_max=e_max)
    good = (np.asarray(galaxies["flags"]) & F.BAD_MOMENTS) == 0
    return {k: v & good for k, v in masks.items()}


def profiles(distortion, stars, model_psf_by_focus, galaxies, fields, params, instrument):
    """Radial profiles of every tab:stats sample and stage (and eq:comb).

    Returns
    -------
    dict of (str, str) -> Table
        (sample, corrections) as in tab:stats -> :func:`ksbcore.diagnostics.radial_profile`
        table, plus ("small galaxies", "model") and ("large galaxies", "model").
    """
    rmax = instrument.corner_radius(params.chips)
    bins = int(params.radial_bins)
    chips = np.asarray(params.chips)

    def profile(table, suffix, mask=None):
        use = np.isin(np.asarray(table["chip"]), chips)
        if mask is not None:
            use &= mask
        x, y = positions(table)
        xc, yc = instrument.centers(np.asarray(table["chip"])[use])
        return dg.radial_profile(x[use], y[use], np.asarray(table["e1" + suffix])[use],
                                 np.asarray(table["e2" + suffix])[use], bins, rmax, center=(xc, yc))

    out = {("camera distortion", Stage.RAW.label): profile(distortion, "")}
    star_tables = dict(stars)
    if len(fields) > 1:
        star_tables = {"+".join(fields): vstack([stars[f] for f in fields], metadata_conflicts="silent"),
                       **star_tables}
    for name, table in star_tables.items():
        good = used_for_psf(table)
        for stage in (Stage.RAW, Stage.DA):
            out[(f"stars {name}", stage.label)] = profile(table, stage.suffix, good)
    for label, table in model_psf_by_focus.items():
        out[(f"model PSF {label}", Stage.RAW.label)] = profile(table, "", np.asarray(table["flags"]) == 0)
    for sample, stages in (("small", (Stage.RAW, Stage.D, Stage.DA)), ("large", tuple(Stage))):
        base = np.asarray(galaxies[sample], bool)
        for stage in stages:
            with np.errstate(invalid="ignore"):
                keep = base & (np.hypot(galaxies["e1" + stage.suffix], galaxies["e2" + stage.suffix])
                               < params.e_max)
            out[(f"{sample} galaxies", stage.label)] = profile(galaxies, stage.suffix, keep)
        with np.errstate(invalid="ignore"):
            keep = base & (np.hypot(galaxies["e1"], galaxies["e2"]) < params.e_max)
        out[(f"{sample} galaxies", "model")] = profile(galaxies, "_comb", keep)
    return out
