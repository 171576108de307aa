"""Multiplicative and additive shear bias of each correction method on the same galaxies.

The recovered shear per pointing and chip (:func:`ksbcore.shear.shear_table`)
against the input shear of a simulation, ``gamma = (1 + m) gamma_true + c``
(:func:`ksbcore.shear.compare_to_truth`), for the ``paper``, ``improved``
and ``exact`` methods.  "The same galaxies": a method's own size subsample
would pick different objects (the exact method's ``d'`` is the intrinsic,
deconvolved size; the moment chains' the observed one), so one selection is
made for every method: the shear sample (``params.shear_sample``) by the
*reference* method's ``d'``, of the galaxies that every method measured
without a ``BAD_MOMENTS`` flag and with final ``|e| < e_max``.  Each method's
run comes from the pipeline's cache (the exact one is the costly one: its
pixel PSF model and the deconvolution of every galaxy), and so does the table.

Each method's shear takes the noise-bias correction its own run takes
(:func:`ksbcore.noise_bias.in_effect`: ``params.noise_bias`` for the exact
method, ``"none"`` for the others, which measure no such bias), as
``shear.ecsv`` does; the table's ``noise_bias`` column says which.  With
``"renoise_selection"`` the method's selection response is computed on the
common selection together with the galaxies that only this method's own cuts
leave out (a shear could bring them in).
"""

import dataclasses

import numpy as np
from astropy.table import Table

from . import flags as F
from .errors import DataError
from .noise_bias import in_effect
from .shear import shear_table
from .vocabulary import Method

__all__ = ["method_bias", "METHODS", "BIAS_COLUMNS"]

#: The methods compared, in the table's order.
METHODS = (Method.PAPER.value, Method.IMPROVED.value, Method.EXACT.value)
#: Columns of :func:`method_bias`.
BIAS_COLUMNS = ("method", "noise_bias", "n_galaxies", "n_chips", "m", "m_err", "c1", "c1_err", "c2", "c2_err", "chi2", "dof")


def _usable(galaxies, params):
    with np.errstate(invalid="ignore"):
        small_e = np.hypot(galaxies["e1_dai"], galaxies["e2_dai"]) < params.e_max
    return small_e & ((np.asarray(galaxies["flags"]) & F.BAD_MOMENTS) == 0) & np.isin(galaxies["chip"], params.chips)


def method_bias(pipeline, params, methods=METHODS, *, reference=Method.IMPROVED.value):
    """m and c of each method on one selection of galaxies (module docstring).

    Parameters
    ----------
    pipeline : ksbcore.pipeline.Pipeline
        On a data set with a truth table (a simulation's input shear).
    params : ksbcore.params.Params
        Every parameter but ``method`` is shared by the runs.
    methods : sequence of str
        Methods to compare.
    reference : str
        The method whose ``d'`` selects the size subsample.

    Returns
    -------
    astropy.table.Table
        :data:`BIAS_COLUMNS`, one row per method in ``methods`` order:
        ``noise_bias`` (the correction of its shear, :func:`ksbcore.noise_bias.in_effect`), ``n_galaxies`` (the selection, the same for every row), ``n_chips``
        (pointing-chip shears fitted), ``m, m_err, c1, c1_err, c2, c2_err``
        (errors from the shears' quoted errors), ``chi2`` and ``dof`` of the
        recovered against the input shear (no free parameter, as
        :func:`ksbcore.shear.compare_to_truth`); ``meta["selection"]`` says
        which galaxies.

    Raises
    ------
    DataError
        No truth table, an unknown method, runs whose galaxies do not line
        up, or fewer than 2 chips with a shear.
    """
    methods = tuple(methods)
    if reference not in methods:
        methods_for_selection = (*methods, reference)
    else:
        methods_for_selection = methods
    if pipeline.dataset.read_truth() is None:
        raise DataError(f"{pipeline.dataset.path}: no truth table, so no m and c (the data set has no input shear)")
    runs = {m: pipeline.resolve(dataclasses.replace(params, method=m)) for m in methods_for_selection}
    key = (tuple(p.key("corrected") for p in runs.values()), methods, reference, params.shear_sample,
           params.e_max, params.small_range, params.large_min)

    def make():
        galaxies = {m: pipeline.galaxies(p) for m, p in runs.items()}
        ref = galaxies[reference]
        for m, table in galaxies.items():
            if len(table) != len(ref) or not (np.array_equal(np.asarray(table["pointing"]), np.asarray(ref["pointing"]))
                                              and np.array_equal(np.asarray(table["chip"]), np.asarray(ref["chip"]))):
                raise DataError(f"method {m!r}: its galaxies do not line up with those of {reference!r}")
        usable = {m: _usable(table, runs[m]) for m, table in galaxies.items()}
        in_sample = np.ones(len(ref), bool)
        if params.shear_sample != "all":
            in_sample = np.asarray(ref[params.shear_sample], bool)
        keep = np.logical_and.reduce(list(usable.values())) & in_sample
        rows = []
        for m in methods:
            correction = in_effect(runs[m])
            given = keep
            if correction == "renoise_selection":
                # its selection response also needs the galaxies a shear could bring in: every galaxy the common
                # selection would take if this method's own cuts let it (shear_table keeps the rest out of <e>,
                # and its selection_response picks the candidates among them)
                given = np.logical_and.reduce([usable[o] for o in usable if o != m] + [in_sample])
            shear = shear_table(galaxies[m][given], chips=runs[m].chips, e_max=runs[m].e_max, sample="all",
                                truth=pipeline.dataset.read_truth(), noise_bias=correction)
            fit = shear.meta.get("truth_fit")
            if fit is None:
                raise DataError(f"method {m!r}: {shear.meta.get('truth_fit_error', 'no fit against the input shear')}")
            rows.append((m, correction, int(keep.sum()), fit["n"], *(fit[k] for k in BIAS_COLUMNS[4:])))
        table = Table(rows=rows, names=BIAS_COLUMNS, dtype=(str, str, int, int, *([float] * 7), int))
        table.meta["selection"] = (f"{int(keep.sum())} galaxies: {params.shear_sample} by the {reference} method's "
                                   f"d', measured by every method with no bad-moment flag and |e| < {params.e_max} "
                                   "at the final stage")
        return table
    return pipeline.derived("method_bias", key, make)
