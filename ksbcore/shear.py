"""The shear of an ensemble of corrected galaxies (paper section "Measurement of the Shear").

A weak distortion changes the mean corrected ellipticity by
``<e_i> = G gamma_i`` (eq:epsilon_gamma) with the shear susceptibility

.. math::
    G = G_1 = 2 - \\langle e^2 \\rangle - \\tfrac12 \\langle \\lambda \\rangle
        - \\tfrac12 \\langle e \\cdot \\mu \\rangle,
    \\qquad G_2 = \\tfrac12 \\langle e \\times \\mu \\rangle,

``e . mu = e1 mu1 + e2 mu2``, ``e x mu = e1 mu2 - e2 mu1``, where the spinors
``lambda, mu`` are those of the corrected moments (normalised with
``omega_g``).  ``G_2`` is parity-odd and vanishes for a population with no
handedness; it is reported as a check, not used.  The shear is
``gamma = <e> / G`` (eq:gamma_epsilon).  For round unweighted sources
``G = 2``.

Noise bias (``noise_bias="second_order"``): ``e`` and ``G_i`` are non-linear
in the pixels, so pixel noise biases ``<e>`` and ``G`` at second order
(``m`` of -1% to -2% at S/N 20 for the exact method); each galaxy's bias
``e1_noise_bias, e2_noise_bias, G_noise_bias``, derived from its moments'
noise covariance (:mod:`ksbcore.noise_bias`), is subtracted from ``e`` and
``G_i`` before they are averaged; ``noise_bias="renoise"`` measures the same
columns by extrapolating copies of the pixels with more noise to zero noise
(:mod:`ksbcore.renoise`); ``noise_bias="renoise_selection"`` subtracts
those and adds the selection's response to shear ``R_S`` to ``G``, which
:func:`shear_table` computes from the galaxies the selection keeps and
those it might (:mod:`ksbcore.selection_response`).  Conventions:
:mod:`ksbcore.conventions`.
"""

import numpy as np
from astropy.table import Table

from . import arguments
from . import flags as F
from ._callable import make_callable
from .errors import DataError
from .noise_bias import CORRECTIONS, NOISE_BIAS_COLUMNS, bias_columns, describe
from .selection_response import sample_response

__all__ = ["shear", "shear_table", "compare_to_truth", "SHEAR_KEYS", "SHEAR_TABLE_COLUMNS"]

#: Keys of the dict :func:`shear` returns.
SHEAR_KEYS = ("n", "n_rejected", "G", "G_err", "G2", "G2_err", "gamma1", "gamma2", "gamma1_err", "gamma2_err",
              "gamma1_err_full", "gamma2_err_full", "e1_mean", "e2_mean", "e1_err", "e2_err", "sigma_e", "R_S1", "R_S2")
_NEEDED = ("e1", "e2", "lam", "mu1", "mu2", "flags")
#: Columns of :func:`shear_table` (``shear.ecsv``), before the truth's.
SHEAR_TABLE_COLUMNS = ("pointing", "chip", "n", "G", "gamma1", "gamma2", "gamma1_err", "gamma2_err")


def _mean_and_error(x, w):
    """Weighted mean and its standard error ``sqrt(n/(n-1) sum w^2 (x - m)^2) / sum w``."""
    sw = w.sum()
    m = (w * x).sum() / sw
    n = len(x)
    if n < 2:
        return m, np.nan
    return m, np.sqrt(n / (n - 1) * (w**2 * (x - m) ** 2).sum()) / sw


def shear(corrected, *, weights=None, noise_bias="none", selection_response=None):
    """Shear susceptibility and shear of an ensemble (eq:epsilon_gamma, eq:gamma_epsilon).

    Parameters
    ----------
    corrected : astropy.table.Table or dict of arrays
        Corrected galaxies (:func:`ksbcore.correct`): columns ``e1, e2, lam,
        mu1, mu2, flags``.
    weights : array_like, optional
        Per-galaxy weights (default equal).  Rows with non-finite or negative
        weights are rejected.
    noise_bias : {"none", "second_order", "renoise", "renoise_selection"}
        Otherwise than ``"none"``: subtract each galaxy's noise bias of
        ``e1, e2`` and ``G_i`` (columns ``e1_noise_bias, e2_noise_bias,
        G_noise_bias`` of :func:`ksbcore.measure_deconvolved` measured with
        that ``noise_bias``: the second-order series or the re-noising
        extrapolation, :mod:`ksbcore.renoise`; a row where one is not finite
        is rejected).  ``"renoise_selection"`` also needs
        ``selection_response``.
    selection_response : array_like of 2 floats, optional
        ``R_S1, R_S2``, the selection's response to shear
        (:func:`ksbcore.selection_response.selection_response`, of the sample
        these galaxies were selected from), added to ``G`` per component:
        ``gamma_i = <e_i> / (G + R_S,i)``.  Needed by ``"renoise_selection"``,
        refused by the others; a NaN component gives a NaN shear.

    Returns
    -------
    dict
        ``n``: galaxies used; ``n_rejected``: rows excluded because
        ``flags != 0`` or a needed value (or weight) is not finite -- never
        dropped silently;
        ``G``, ``G2``: susceptibilities (above) with ``G_err``, ``G2_err`` the
        standard errors of the means of the per-galaxy terms;
        ``gamma1, gamma2 = <e1>/G, <e2>/G``;
        ``gamma1_err, gamma2_err``: 1-sigma, the standard error of ``<e>``
        divided by ``G`` -- the scatter of ``G`` is **not** included (it is a
        second-order effect for a small shear);
        ``gamma1_err_full, gamma2_err_full``: the delta-method error of the
        ratio ``<e>/<G_i>``, which does include ``G``'s scatter and its
        correlation with ``e``;
        ``e1_mean, e2_mean, e1_err, e2_err``: the mean ellipticity and its
        standard error; ``sigma_e``: ``sqrt(<e1^2 + e2^2>/2)`` about zero;
        ``R_S1, R_S2``: the selection response used (NaN without one; its
        own noise is not in the errors).
        Values are NaN when ``n`` is 0 (errors when ``n`` < 2).

    Examples
    --------
    Round unweighted sources (``lambda = mu = 0``) have ``G = 2``:

    >>> r = shear({"e1": [0.04, 0.02], "e2": [0.0, 0.0], "lam": [0.0, 0.0],
    ...            "mu1": [0.0, 0.0], "mu2": [0.0, 0.0], "flags": [0, 0]})
    >>> print(round(r["G"], 4), round(r["gamma1"], 6), r["n"], r["n_rejected"])
    1.999 0.015008 2 0
    """
    if not hasattr(corrected, "colnames") and not isinstance(corrected, dict):
        msg = f"corrected: must be a Table or a dict of columns, got {type(corrected).__name__}"
        raise DataError(msg)
    names = corrected.colnames if hasattr(corrected, "colnames") else list(corrected)
    if noise_bias not in CORRECTIONS:
        raise DataError(f"noise_bias: expected one of {', '.join(CORRECTIONS)}, got {noise_bias!r}")
    response = _response(noise_bias, selection_response)
    needed = _NEEDED + (NOISE_BIAS_COLUMNS if noise_bias != "none" else ())
    missing = [c for c in needed if c not in names]
    if missing:
        msg = f"corrected table lacks column(s) {', '.join(missing)}"
        raise DataError(msg + (f" (noise_bias={noise_bias!r})" if noise_bias != "none" else ""))
    cols = {c: np.asarray(corrected[c], dtype=float) for c in needed if c != "flags"}
    flags = np.asarray(corrected["flags"])
    n_rows = len(flags)
    lengths = {c: len(np.atleast_1d(corrected[c])) for c in needed}
    if len(set(lengths.values())) > 1:
        msg = f"corrected: columns of different lengths ({lengths}); nothing is broadcast"
        raise DataError(msg)
    w = np.ones(n_rows) if weights is None else arguments.numbers(weights, "weights", unit=None)
    if w.shape != (n_rows,):
        msg = f"weights must have one value per row ({n_rows}), got shape {w.shape}"
        raise DataError(msg)
    good = (flags == 0) & np.isfinite(w) & (w >= 0)
    for values in cols.values():
        good &= np.isfinite(values)
    good &= w > 0
    n = int(good.sum())
    out = dict.fromkeys(SHEAR_KEYS, np.nan)
    out.update(n=n, n_rejected=int(n_rows - n))
    if n == 0:
        return out
    e1, e2, lam, mu1, mu2 = (cols[c][good] for c in ("e1", "e2", "lam", "mu1", "mu2"))
    w = w[good]
    # Per-galaxy terms whose means are G and G2.
    G_i = 2.0 - (e1**2 + e2**2) - 0.5 * lam - 0.5 * (e1 * mu1 + e2 * mu2)
    G2_i = 0.5 * (e1 * mu2 - e2 * mu1)
    if noise_bias != "none":
        # G2_i keeps its noise bias: it is a check of parity, not used
        b1, b2, bG = (cols[c][good] for c in NOISE_BIAS_COLUMNS)
        e1, e2, G_i = e1 - b1, e2 - b2, G_i - bG
    G, G_err = _mean_and_error(G_i, w)
    G2, G2_err = _mean_and_error(G2_i, w)
    out.update(G=G, G_err=G_err, G2=G2, G2_err=G2_err)
    sw = w.sum()
    for k, e, r in (("1", e1, response[0]), ("2", e2, response[1])):
        m, err = _mean_and_error(e, w)
        # the selection's response is a constant of the sample: it shifts the denominator alone
        denominator = G + r
        gamma = m / denominator
        out[f"e{k}_mean"], out[f"e{k}_err"] = m, err
        out[f"gamma{k}"], out[f"gamma{k}_err"] = gamma, err / abs(denominator)
        if n > 1:
            # Linearised ratio of means: d(gamma) = (de - gamma dG) / (G + R_S).
            resid = (e - m) - gamma * (G_i - G)
            out[f"gamma{k}_err_full"] = np.sqrt(n / (n - 1) * (w**2 * resid**2).sum()) / sw / abs(denominator)
    if selection_response is not None:
        out["R_S1"], out["R_S2"] = response
    out["sigma_e"] = float(np.sqrt((w * (e1**2 + e2**2)).sum() / sw / 2))
    return {k: (float(v) if k not in ("n", "n_rejected") else v) for k, v in out.items()}


def _response(noise_bias, selection_response):
    """``R_S`` as two floats (zero where none applies), with a one-line error where it and
    ``noise_bias`` disagree."""
    if selection_response is None:
        if noise_bias == "renoise_selection":
            raise DataError("noise_bias='renoise_selection': needs selection_response (R_S1, R_S2; "
                            "shear_table computes it from the galaxies the selection might keep)")
        return np.zeros(2)
    if noise_bias != "renoise_selection":
        raise DataError(f"selection_response: only with noise_bias='renoise_selection', got {noise_bias!r}")
    response = np.asarray(selection_response, float)
    # NaN (a sheared selection kept no galaxy) is allowed: that component's shear is then NaN, not a guess
    if response.shape != (2,) or np.isinf(response).any():
        raise DataError(f"selection_response: expected 2 numbers (R_S1, R_S2), got {selection_response!r}")
    return response


def compare_to_truth(table):
    """How well recovered shears match known input shears (a simulation's truth).

    The model is ``gamma_rec = (1 + m) gamma_true + c_i`` for both components
    i = 1, 2 at once (one multiplicative bias ``m``, an additive ``c_i`` per
    component), fitted by weighted least squares with the quoted errors.

    Parameters
    ----------
    table : astropy.table.Table
        One row per chip (``shear.ecsv``): ``gamma1, gamma2, gamma1_err,
        gamma2_err, gamma1_true, gamma2_true``.  Rows with a non-finite value
        or a non-positive error are left out and counted in ``n_rejected``.

    Returns
    -------
    dict
        ``n``: chips used; ``n_rejected``; ``chi2_1, chi2_2``: sum over chips
        of ``((gamma_i - gamma_i_true) / gamma_i_err)^2`` (no free
        parameter), ``dof = 2 n``, ``chi2 = chi2_1 + chi2_2``; ``m, m_err,
        c1, c1_err, c2, c2_err`` of the fit above (errors from the quoted
        errors alone, not rescaled by the fit's chi2).

    Raises
    ------
    DataError
        If a column is missing, or fewer than 2 chips are usable.
    """
    names = ("gamma1", "gamma2", "gamma1_err", "gamma2_err", "gamma1_true", "gamma2_true")
    missing = [c for c in names if c not in table.colnames]
    if missing:
        raise DataError(f"shear table has no column {', '.join(missing)} (a truth table is needed)")
    cols = {c: np.asarray(table[c], float) for c in names}
    with np.errstate(invalid="ignore"):
        ok = np.all([np.isfinite(v) for v in cols.values()], axis=0) & (cols["gamma1_err"] > 0) & \
            (cols["gamma2_err"] > 0)
    n = int(ok.sum())
    if n < 2:
        raise DataError(f"only {n} chips have a finite shear and error: at least 2 are needed")
    out = {"n": n, "n_rejected": int(len(ok) - n)}
    rec, w, design = [], [], []
    for k in (1, 2):
        g, err, t = cols[f"gamma{k}"][ok], cols[f"gamma{k}_err"][ok], cols[f"gamma{k}_true"][ok]
        out[f"chi2_{k}"] = float((((g - t) / err) ** 2).sum())
        # gamma_rec - gamma_true = m gamma_true + c_k
        rec.append(g - t)
        w.append(err ** -2.0)
        design.append(np.column_stack([t, np.full(n, k == 1, float), np.full(n, k == 2, float)]))
    y, w, a = np.concatenate(rec), np.concatenate(w), np.vstack(design)
    cov = np.linalg.inv(a.T @ (w[:, None] * a))
    m, c1, c2 = cov @ (a.T @ (w * y))
    out.update(chi2=out["chi2_1"] + out["chi2_2"], dof=2 * n, m=float(m), m_err=float(np.sqrt(cov[0, 0])),
               c1=float(c1), c1_err=float(np.sqrt(cov[1, 1])), c2=float(c2), c2_err=float(np.sqrt(cov[2, 2])))
    return out


def shear_table(galaxies, *, chips, e_max, sample="large", truth=None, noise_bias="none", size_cuts=None):
    """``shear.ecsv``: the shear of each pointing and chip (eq:gamma_epsilon, :func:`shear`).

    Parameters
    ----------
    galaxies : Table
        Corrected galaxies (:meth:`ksbcore.pipeline.Pipeline.galaxies`):
        ``pointing, chip, flags``, the final stage ``e1_dai, e2_dai``,
        ``lam_final, mu1_final, mu2_final, nu1_final, nu2_final, d2_final``,
        ``omega_g`` and the boolean subsamples ``small, large``.
    chips : sequence of int
        Chips, one row each per pointing (in this order).
    e_max : float
        Galaxies with final ``|e| < e_max`` and no ``BAD_MOMENTS`` bit are used.
    sample : {"large", "small", "all"}
        Size subsample used.
    truth : Table or None
        ``pointing, chip, gamma1_true, gamma2_true`` (a simulation's input
        shear): adds those columns and, in ``meta``, the fit of
        :func:`compare_to_truth` as ``truth_fit`` (or why there is none as
        ``truth_fit_error``).
    noise_bias : {"none", "second_order", "renoise", "renoise_selection"}
        As :func:`shear` (``galaxies`` then needs the noise-bias columns);
        recorded in ``meta["noise_bias"]`` when not ``"none"``.
        ``"renoise_selection"`` also computes the selection response ``R_S``
        (:mod:`ksbcore.selection_response`) of the sample on all ``chips`` and
        pointings at once, from the galaxies that the selection keeps or that
        a shear could move into it (flagged only ``NOT_POSITIVE_DEFINITE``),
        and uses it on every chip; ``meta["selection_response"]`` holds
        ``R_S1, R_S2``, their errors, the step and the number of candidates.
        ``galaxies`` then needs the raw spinors ``lam, mu1, mu2, nu1, nu2``,
        ``d2`` and ``dprime``.
    size_cuts : (small_range, large_min), optional
        The size subsamples' bounds (pixels, as :class:`ksbcore.params.Params`),
        needed by ``"renoise_selection"`` unless ``sample="all"``: a galaxy
        whose quadrupole is not positive definite is in neither subsample
        column, but a shear may bring it into the one its ``d'`` is in.

    Returns
    -------
    Table
        :data:`SHEAR_TABLE_COLUMNS`, one row per pointing (sorted) and chip;
        ``n = 0`` and NaN where a chip has no galaxy; ``meta["sample"]``
        says which galaxies.
    """
    with np.errstate(invalid="ignore"):
        keep = np.hypot(galaxies["e1_dai"], galaxies["e2_dai"]) < e_max
    keep &= (np.asarray(galaxies["flags"]) & F.BAD_MOMENTS) == 0
    if sample != "all":
        keep &= np.asarray(galaxies[sample], bool)
    keep &= np.isin(galaxies["chip"], chips)
    sub = galaxies[keep]
    final = Table({"e1": sub["e1_dai"], "e2": sub["e2_dai"], "lam": sub["lam_final"],
                   "mu1": sub["mu1_final"], "mu2": sub["mu2_final"], "nu1": sub["nu1_final"],
                   "nu2": sub["nu2_final"], "omega_g": sub["omega_g"], "d2": sub["d2_final"],
                   "flags": np.zeros(len(sub), np.int64)})
    for name, column in bias_columns(sub, noise_bias).items():
        final[name] = column
    options, response = {}, None
    if noise_bias == "renoise_selection":
        # one response for the whole sample: the selection is the population's, and a chip's few galaxies near
        # its boundary would give a response noisier than the shear it corrects (one crossing ~ 1 / (2 d n))
        response = sample_response(galaxies, chips, sample, size_cuts, e_max)
        options["selection_response"] = [response["R_S1"], response["R_S2"]]
    rows = []
    pointing = np.asarray(sub["pointing"]).astype(str)
    chip = np.asarray(sub["chip"], int)
    for p in sorted(set(np.asarray(galaxies["pointing"]).astype(str))):
        for c in chips:
            sel = (pointing == p) & (chip == c)
            s = shear(final[sel], noise_bias=noise_bias, **options) if sel.any() else {"n": 0}
            rows.append((p, c, int(s["n"]), *(float(s.get(k, np.nan)) for k in
                         ("G", "gamma1", "gamma2", "gamma1_err", "gamma2_err"))))
    table = Table(rows=rows or None, names=SHEAR_TABLE_COLUMNS,
                  dtype=(str, int, int, float, float, float, float, float))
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
    table.meta["sample"] = f"{sample} galaxies, stage d,a,i, |e| < {e_max}"
    if noise_bias != "none":
        table.meta["noise_bias"] = describe(noise_bias)
    if response is not None:
        table.meta["selection_response"] = response
    return table


# ksbcore.shear is this module, and calling it calls shear() (ksbcore._callable)
make_callable(__name__)
