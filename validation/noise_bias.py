"""Where the noise bias of the exact method at S/N 20 comes from (issue 11 section 5).

    python validation/noise_bias.py [--psf A] [--bin small|large] [--pairs 8] [--snr 20] [--noise-bias]
                                    [--renoise] [--common-noise] [--population [--steps 0.25,0.5]
                                    [--copy-draws 1]]

The grid (``grid_summary.py``) measures ``m(S/N 20) - m(noiseless)``; this
splits it for the galaxies of one size bin and one PSF orientation,
for ``built`` (``build_psf_image`` + ``measure_deconvolved``), on the same
rings, shears and noise pairs (``+n, -n``) as ``shear_recovery.py --noise``:

``total``
    ``<e_noisy> / G_noisy`` against the noiseless ``<e> / G``, each sample
    after its own flags (as the grid does).
``common``
    the same with one sample: galaxies flagged in a realisation are left out
    of the noiseless estimate too.  ``total - common`` is what the flags do.
``numerator``
    ``<e_noisy> / G_noiseless`` (common sample): the bias of the mean
    ellipticity; ``total - numerator`` is the bias of the susceptibility G
    (its ``e^2``, ``lambda``, ``mu`` terms measured on noisy moments).
``moments``
    ``e(<j>) / G_noiseless``, ``e`` of each galaxy's noise-averaged moments
    ``j11, j12, j22``: what a bias of the moments themselves does (the
    centroid's noise: moments about a noisy centre are biased at second
    order; the weight's dependence on the centre).  ``numerator - moments``
    is the ratio's own bias (``e = (j11 - j22)/(j11 + j22)`` is a ratio of
    noisy numbers: ``E[N/D] - N/D = (N Var D - D Cov(N, D)) / D^3`` at second
    order), and ``predicted`` is that expansion with each galaxy's covariance
    of ``N, D`` over the realisations.
``corrected`` (with ``--noise-bias``)
    ``total`` with each galaxy's second-order noise bias of ``e`` and ``G_i``
    subtracted (:mod:`ksbcore.noise_bias`, ``Params.noise_bias =
    "second_order"``), on the same realisations; ``corrected: e`` is
    ``numerator`` with ``e``'s correction, ``corrected: G`` is ``<e_noiseless>
    / G`` with ``G`` noisy and corrected: what is left of each part.
``corrected: common`` (with ``--noise-bias``)
    ``corrected`` on the common sample (``common`` corrected): what the
    correction leaves without the flags' selection.
``renoise``, ``renoise: e``, ``renoise: G``, ``renoise: common`` (with ``--renoise``)
    the same four with the re-noising extrapolation (:mod:`ksbcore.renoise`,
    ``Params.noise_bias = "renoise"``) instead of the second-order series,
    on the same realisations (its copies' noise seeded ``(noise seed,
    pair)``, common to the four shears with ``--common-noise``).
``population``, ``population: e``, ``population: G`` (with ``--population``)
    the sample-level re-noising: copies ``d +- sqrt(k) n'`` of every
    realisation (``k`` from ``--steps``, default the renoise steps 0.25, 0.5;
    ``n'`` the renoise copies' draw, plus ``--copy-draws - 1`` independent
    ones) measured and flagged as the data; per galaxy the kept indicator
    ``K`` and ``K e``, ``K G_i`` are extrapolated to ``s = 0``
    (:func:`sample_contributions`, the weights of
    ``ksbcore.renoise.extrapolation_weights``, the copies averaged at each
    level) and ``gamma = sum (K e)^ / sum (K G)^`` (:func:`sample_estimate`).
    The expectation of every copy's term is the sample's at noise ``s``,
    flags and all, so the selection's noise dependence is extrapolated with
    the estimator's; ``: e`` and ``: G`` are its two halves (as for
    ``renoise``).  ``population: linear``: the first step alone (the line
    through ``s = 1`` and ``1 + k``); ``population: gamma(s)``: each level's
    whole-sample ``gamma(s)`` extrapolated instead of the sums.
``smooth lo-hi``, ``smooth lo-hi: none`` (with ``--population``)
    ``population`` with a smooth weight in ``|e|`` instead of the flags (1
    below ``lo``, 0 above ``hi``, a quintic between; the flag
    NOT_POSITIVE_DEFINITE is ``|e| >= 1`` or ``T <= 0``, reached only through
    ``|e| = 1``, where the weight is 0 already): ``W F`` is a smooth function
    of the pixels across the flag.  ``: none``: the weighted estimator
    uncorrected.
``renoise: degrade``, ``renoise: uncorrected`` and their ``, common`` (with ``--population``)
    the per-galaxy renoise rebuilt from the copies, where a copy is flagged
    with the highest order its kept copies allow (a level whose antithetic
    pair is kept: the line through ``s = 1`` and ``1 + k``), else the
    second-order series (needs ``--noise-bias``) or no correction.
``renoise + R_S d`` and ``renoise + R_S d, A`` (with ``--renoise``)
    ``renoise`` with the selection's response to shear added to the
    susceptibility, as metacalibration's ``R_S``: the mean of the noisy
    ``e`` over the galaxies that would be kept were each sheared by ``+d``
    and by ``-d`` along the component (``|e + de| < 1``, i.e. positive
    definite, no other flag, ``T > 0``), ``R_S = (<e>_S+ - <e>_S-) / 2 d``,
    and ``gamma = <e - b> / (<G_i - b_G> + R_S)``.  ``de`` is each galaxy's
    own response to the shear: ``G_i d`` along the component, or (``, A``)
    both components moved by the shear columns of the matrix ``A_ij`` of
    the paper's section "Measurement of the Shear" (``2 - 2 e_1^2 - e_1
    mu_1 - lambda/2 - nu_1/2`` ... with ``nu``), at the noisy moments.  No
    copy and no simulation: the data's own selection, sheared.
``G: lambda`` and ``G: e, mu``
    ``<e_noiseless> / G`` with only ``lambda`` (the isotropic fourth-order
    term), or only ``e`` and ``mu``, of G taken from the noisy galaxies: which
    term of the susceptibility carries its bias.

m is fitted per component over the four shears (one PSF orientation:
``c`` holds the PSF leakage, ``m`` does not need the rotated PSF); errors
are the scatter over the noise pairs divided by sqrt(pairs) (for ``moments``
and ``predicted``, built from every realisation's mean, that scatter is not
their noise: take the ``numerator``'s error for them).  The "G:" variants
keep the noiseless ``e``, so their errors are small: only G is noisy there.
Results: ``results/noise_bias_<PSF>_<bin>[_corrected][_renoise][_population][_steps..][_draws..].ecsv``.
What the population variants measure, and why none is used: :mod:`ksbcore.renoise`'s docstring.
"""

import argparse
import time

import numpy as np
from recovery_setup import N_ORIENT, PSFS, SHEARS, SIZES, Setup
from shear_recovery import run_setup
from study_results import write

from ksbcore.flags import NOT_POSITIVE_DEFINITE
from ksbcore.renoise import RENOISE_STEPS, extrapolation_weights
from ksbcore.selection_response import RAW_SPINORS, selection_response
from ksbcore.selection_response import response_matrix as ksbcore_response_matrix

#: the hlr whose rings fall in each size bin (the grid's log: 1 < d' < 1.5 small, d' > 1.5 large)
BINS = {"small": {"exp": (1.0, 1.4, 2.0), "deV": (0.9, 1.4)}, "large": {"exp": (3.0,), "deV": (2.0, 3.0, 4.5)}}


def _m(gamma):
    """m per component from gamma_hat (4, 2) over SHEARS."""
    return np.array([np.polyfit(SHEARS[:, k], gamma[:, k], 1)[0] - 1 for k in range(2)])


def _susceptibility(t):
    e1, e2 = t["e1"], t["e2"]
    return 2.0 - (e1**2 + e2**2) - 0.5 * t["lam"] - 0.5 * (e1 * t["mu1"] + e2 * t["mu2"])


def _columns(table):
    names = ("e1", "e2", "lam", "mu1", "mu2", "nu1", "nu2", "j11", "j22", "j12")
    return {c: np.asarray(table[c], float) for c in names}


def sample_contributions(terms, keep, copy_terms, copy_keep, steps=RENOISE_STEPS):
    """Each galaxy's part of the sample-level ("population") extrapolation (module docstring).

    Parameters
    ----------
    terms : (G, 3) array
        ``F(d)``: ``e1, e2, G_i`` of the data (``ksbcore.renoise.estimator_terms``; any value where not kept).
    keep : (G,) array of bool or float
        The data's selection (unflagged, in the sample), or a weight in [0, 1] (the "smooth" variants).
    copy_terms : (L, 2 D, G, 3) array
        The same terms of the copies ``d +- sqrt(k_l) n'`` (``L = len(steps)``, ``D`` draws of ``n'``).
    copy_keep : (L, 2 D, G) array of bool or float
        Each copy's own selection (or weight), made as the data's.
    steps : sequence of float
        The copies' added variances ``k_l`` (units of ``sigma^2``).

    Returns
    -------
    (G, 4) array
        ``(K^, (K e1)^, (K e2)^, (K G)^)``: the extrapolations to zero noise (weights
        ``ksbcore.renoise.extrapolation_weights`` at ``s = 1, 1 + k_l``) of the kept indicator ``K`` and
        of ``K F``, the copies averaged at each level.  Their sums over a sample are the sample's
        ``N, N <e>, N G`` at zero noise, selection included.
    """
    keep = np.asarray(keep, float)
    copy_keep = np.asarray(copy_keep, float)
    weights = extrapolation_weights([1.0, *(1.0 + np.asarray(steps, float))])

    def kept(k, f):  # (..., 4): K and K F, zero where not kept (a flagged copy's values unused)
        return np.concatenate([k[..., None], np.where(k[..., None] > 0, k[..., None] * f, 0.0)], -1)

    out = weights[0] * kept(keep, np.asarray(terms, float))
    copies = kept(copy_keep, np.asarray(copy_terms, float)).mean(1)  # (L, G, 4): +- averaged
    return out + np.tensordot(weights[1:], copies, axes=(0, 0))


def sample_estimate(contributions):
    """``gamma, <e>, G`` of a sample from :func:`sample_contributions` (rows: galaxies):
    ``gamma_k = sum (K e_k)^ / sum (K G)^`` (eq:gamma_epsilon, the means' common ``sum K^``
    cancelled), ``<e_k> = sum (K e_k)^ / sum K^``, ``G = sum (K G)^ / sum K^`` (eq:epsilon_gamma)."""
    K, Ke1, Ke2, KG = np.asarray(contributions, float).sum(0)
    return np.array([Ke1, Ke2]) / KG, np.array([Ke1, Ke2]) / K, KG / K


#: applied shears of the "renoise + R_S" variants' selection response
SELECTION_SHEARS = (0.003, 0.01, 0.03)
#: (|e| where the smooth weight starts to fall, |e| where it is 0) of the "smooth" variants
SMOOTH = ((0.6, 0.95), (0.5, 0.8))


def smooth_weight(e, lo, hi):
    """1 below ``lo``, 0 above ``hi``, a quintic smoothstep between (continuous to the 2nd derivative)."""
    u = np.clip((np.asarray(e, float) - lo) / (hi - lo), 0.0, 1.0)
    with np.errstate(invalid="ignore"):
        return np.where(np.isfinite(u), 1.0 - u**3 * (10 - 15 * u + 6 * u**2), 0.0)


def _copy_arrays(copies, n_real, n, ok_clean, n_steps):
    """Terms ``e1, e2, G_i`` (n_real, L, 2 D, n, 3) and selection (n_real, L, 2 D, n) of the copies
    (``L = n_steps`` levels, ``D`` draws of the copies' noise, each antithetic)."""
    shape = (n_real, n_steps, len(copies) // (n_real * n * n_steps), n)
    c = {k: v.reshape(shape) for k, v in _columns(copies).items()}
    keep = ((np.asarray(copies["flags"]).reshape(shape) == 0) & np.isfinite(c["e1"]) & np.isfinite(c["e2"])
            & ok_clean)
    return np.stack([c["e1"], c["e2"], _susceptibility(c)], -1), keep


def decompose(clean, noisy, shear_index, n_real, renoised=None, copies=None, steps=RENOISE_STEPS):
    """m of every variant (module docstring) per noise pair: dict name -> (pairs, 2); ``renoised``
    (the same realisations measured with ``noise_bias="renoise"``) adds the "renoise" variants,
    ``copies`` (their copies with added variances ``steps``, ``built+copies``) the "population" ones."""
    n = len(shear_index)
    c = _columns(clean)
    z = {k: v.reshape(n_real, n) for k, v in _columns(noisy).items()}
    ok_clean = (np.asarray(clean["flags"]) == 0) & np.isfinite(c["e1"]) & np.isfinite(c["e2"])
    ok = ((np.asarray(noisy["flags"]).reshape(n_real, n) == 0) & np.isfinite(z["e1"]) & np.isfinite(z["e2"])
          & ok_clean[None])
    g_clean = _susceptibility(c)
    g_noisy = _susceptibility(z)
    # noise-averaged moments per galaxy (over the realisations where it is measured)
    w = ok.astype(float)
    cnt = np.maximum(w.sum(0), 1)
    jm = {k: np.where(ok, z[k], 0).sum(0) / cnt for k in ("j11", "j22", "j12")}
    tr = jm["j11"] + jm["j22"]
    e_mom = np.stack([(jm["j11"] - jm["j22"]) / tr, 2 * jm["j12"] / tr], -1)
    # second-order prediction of E[N/D] - N/D from each galaxy's covariance over realisations
    N1, N2, D = z["j11"] - z["j22"], 2 * z["j12"], z["j11"] + z["j22"]
    pred = []
    for num in (N1, N2):
        mn = np.where(ok, num, 0).sum(0) / cnt
        md = np.where(ok, D, 0).sum(0) / cnt
        var_d = np.where(ok, (D - md) ** 2, 0).sum(0) / np.maximum(cnt - 1, 1)
        cov = np.where(ok, (num - mn) * (D - md), 0).sum(0) / np.maximum(cnt - 1, 1)
        pred.append(mn / md + (mn * var_d - md * cov) / md**3)
    e_pred = np.stack(pred, -1)
    pairs = n_real // 2
    g_lam = 2.0 - (c["e1"]**2 + c["e2"]**2) - 0.5 * z["lam"] - 0.5 * (c["e1"] * c["mu1"] + c["e2"] * c["mu2"])
    g_emu = 2.0 - (z["e1"]**2 + z["e2"]**2) - 0.5 * c["lam"] - 0.5 * (z["e1"] * z["mu1"] + z["e2"] * z["mu2"])
    names = ["total", "common", "numerator", "moments", "predicted", "G: lambda", "G: e, mu"]
    corrected = "e1_noise_bias" in noisy.colnames
    if corrected:
        bias = {k: np.asarray(noisy[f"{k}_noise_bias"], float).reshape(n_real, n) for k in ("e1", "e2", "G")}
        ok &= np.isfinite(bias["e1"]) & np.isfinite(bias["e2"]) & np.isfinite(bias["G"])
        names += ["corrected", "corrected: e", "corrected: G", "corrected: common"]
    if renoised is not None:
        rbias = {k: np.asarray(renoised[f"{k}_noise_bias"], float).reshape(n_real, n) for k in ("e1", "e2", "G")}
        ok &= np.isfinite(rbias["e1"]) & np.isfinite(rbias["e2"]) & np.isfinite(rbias["G"])
        names += ["renoise", "renoise: e", "renoise: G", "renoise: common"]
        # the selection's response to an applied shear (as metacalibration's R_S), from the analytic response
        # de = G_i dgamma of each galaxy (eq:epsilon_gamma): kept when |e + G_i dgamma| < 1 (positive definite)
        flags_n = np.asarray(noisy["flags"]).reshape(n_real, n)
        other = ((flags_n & ~NOT_POSITIVE_DEFINITE) != 0) | ~np.isfinite(z["e1"]) | ~ok_clean[None]
        trace_ok = (z["j11"] + z["j22"]) > 0
        g_corr = g_noisy - rbias["G"]
        # the shear columns of the matrix A_ij (section "Measurement of the Shear"): de_i = A_ij gamma_j
        e1n, e2n = z["e1"], z["e2"]
        response_matrix = np.stack([
            np.stack([2 - 2 * e1n**2 - e1n * z["mu1"] - 0.5 * z["lam"] - 0.5 * z["nu1"],
                      -2 * e1n * e2n - e1n * z["mu2"] - 0.5 * z["nu2"]], -1),
            np.stack([-2 * e1n * e2n - e2n * z["mu1"] - 0.5 * z["nu2"],
                      2 - 2 * e2n**2 - e2n * z["mu2"] - 0.5 * z["lam"] + 0.5 * z["nu1"]], -1)], -2)  # [.., i, j]
        names += [f"renoise + R_S {d:g}" for d in SELECTION_SHEARS]
        names += [f"renoise + R_S {d:g}, A" for d in SELECTION_SHEARS] + ["renoise_selection (ksbcore)"]
    if copies is not None:
        ok_data = ((np.asarray(noisy["flags"]).reshape(n_real, n) == 0) & np.isfinite(z["e1"]) & np.isfinite(z["e2"])
                   & ok_clean[None])
        data_terms = np.stack([z["e1"], z["e2"], g_noisy], -1)
        copy_terms, copy_keep = _copy_arrays(copies, n_real, n, ok_clean, len(steps))
        # per realisation (n_real, n, 4): the extrapolated K, K e1, K e2, K G; with the first step alone (linear)
        contrib = np.stack([sample_contributions(data_terms[r], ok_data[r], copy_terms[r], copy_keep[r], steps)
                            for r in range(n_real)])
        contrib_lin = np.stack([sample_contributions(data_terms[r], ok_data[r], copy_terms[r, :1], copy_keep[r, :1],
                                                     steps[:1]) for r in range(n_real)])
        level_w = extrapolation_weights([1.0, *(1.0 + np.asarray(steps, float))])
        names += ["population", "population: e", "population: G", "population: linear", "population: gamma(s)"]
        # a smooth weight in |e| that reaches 0 before the quadrupole stops being positive definite (|e| = 1):
        # W F is then a smooth function of the pixels across the flag, and its per-galaxy extrapolation has
        # no discrete entries or exits
        smooth = {}
        for lo, hi in SMOOTH:
            w_data = np.where(ok_data, smooth_weight(np.hypot(z["e1"], z["e2"]), lo, hi), 0.0)
            w_copy = np.where(copy_keep, smooth_weight(np.hypot(copy_terms[..., 0], copy_terms[..., 1]), lo, hi), 0.0)
            smooth[f"smooth {lo:g}-{hi:g}"] = np.stack([sample_contributions(data_terms[r], w_data[r], copy_terms[r],
                                                                             w_copy[r], steps) for r in range(n_real)])
            smooth[f"smooth {lo:g}-{hi:g}: none"] = np.stack([sample_contributions(data_terms[r], w_data[r],
                                                                                   copy_terms[r, :0], w_copy[r, :0], ())
                                                              for r in range(n_real)])
        names += list(smooth)
        # per galaxy, the highest order its kept copies allow (all: 15, -24, 10; one level's antithetic pair:
        # the line through s = 1 and 1 + k), else the second-order series ("degrade") or nothing ("uncorrected")
        pair_kept = copy_keep.all(2)  # (n_real, L, n)
        level_mean = np.where(copy_keep[..., None], copy_terms, 0.0).mean(2)  # (n_real, L, n, 3)
        extrapolated = np.where(pair_kept.all(1)[..., None], level_w[0] * data_terms
                                + np.tensordot(level_w[1:], level_mean, axes=(0, 1)), np.nan)
        for l, k in enumerate(steps):
            line = np.isnan(extrapolated[..., 0]) & pair_kept[:, l]
            extrapolated[line] = ((1 + 1 / k) * data_terms - level_mean[:, l] / k)[line]
        fallback = {"renoise: degrade": np.stack([bias[k] for k in ("e1", "e2", "G")], -1) if corrected
                    else np.full(data_terms.shape, np.nan), "renoise: uncorrected": np.zeros(data_terms.shape)}
        degraded = {name: np.where(np.isnan(extrapolated), b, data_terms - extrapolated)
                    for name, b in fallback.items()}
        names += [*degraded, *(f"{name}, common" for name in degraded)]
        # the galaxies kept in every realisation and every copy: where the selection plays no part
        never = ok.all(0) & copy_keep.all(axis=(0, 1, 2))
        print(f"  kept in every realisation and copy: {int(never.sum())} of {n} galaxies; kept in the data, flagged "
              f"in a copy: {(ok & ~copy_keep.all(axis=(1, 2))).mean():.2%}, flagged in the data: {(~ok).mean():.2%} "
              "of the realisations' galaxies")
        names += ["none: never flagged"] + (["renoise: never flagged"] if renoised is not None else [])
    out = {k: [] for k in names}
    for p in range(pairs):
        rows = [2 * p, 2 * p + 1]
        gam = {k: np.zeros((len(SHEARS), 2)) for k in out}
        for s in range(len(SHEARS)):
            on = shear_index == s
            own = ok[rows][:, on]
            e_n = np.stack([z["e1"][rows][:, on], z["e2"][rows][:, on]], -1)
            g_n = g_noisy[rows][:, on]
            e_c = np.stack([c["e1"][on], c["e2"][on]], -1)
            g_c = g_clean[on]
            own_clean = ok_clean[on]
            ref = e_c[own_clean].mean(0) / g_c[own_clean].mean()
            ref_common = np.stack([e_c] * 2)[own].mean(0) / np.stack([g_c] * 2)[own].mean()
            gam["total"][s] = e_n[own].mean(0) / g_n[own].mean() - ref
            if corrected:
                b_e = np.stack([bias["e1"][rows][:, on], bias["e2"][rows][:, on]], -1)
                b_g = bias["G"][rows][:, on]
                gam["corrected"][s] = (e_n - b_e)[own].mean(0) / (g_n - b_g)[own].mean() - ref
                # each half of the correction alone (common sample): numerator with e's, G with G's
                gam["corrected: e"][s] = (e_n - b_e)[own].mean(0) / np.stack([g_c] * 2)[own].mean() - ref_common
                gam["corrected: G"][s] = np.stack([e_c] * 2)[own].mean(0) / (g_n - b_g)[own].mean() - ref_common
                gam["corrected: common"][s] = (e_n - b_e)[own].mean(0) / (g_n - b_g)[own].mean() - ref_common
            if renoised is not None:
                r_e = np.stack([rbias["e1"][rows][:, on], rbias["e2"][rows][:, on]], -1)
                r_g = rbias["G"][rows][:, on]
                gam["renoise"][s] = (e_n - r_e)[own].mean(0) / (g_n - r_g)[own].mean() - ref
                gam["renoise: e"][s] = (e_n - r_e)[own].mean(0) / np.stack([g_c] * 2)[own].mean() - ref_common
                gam["renoise: G"][s] = np.stack([e_c] * 2)[own].mean(0) / (g_n - r_g)[own].mean() - ref_common
                gam["renoise: common"][s] = (e_n - r_e)[own].mean(0) / (g_n - r_g)[own].mean() - ref_common
                for d, tensor in ((d, t) for t in (False, True) for d in SELECTION_SHEARS):
                    gk = g_corr[rows][:, on]
                    A = response_matrix[rows][:, on]
                    base = ~other[rows][:, on] & trace_ok[rows][:, on]
                    response = np.zeros(2)
                    for comp in range(2):
                        kept = []
                        for sign in (1.0, -1.0):
                            e_sh = e_n.copy()
                            if tensor:  # the applied shear along component comp moves both components
                                e_sh = e_sh + sign * d * A[..., :, comp]
                            else:
                                e_sh[..., comp] = e_sh[..., comp] + sign * d * gk
                            kept.append(base & (np.hypot(e_sh[..., 0], e_sh[..., 1]) < 1))
                        # <e> over the galaxies selected on the sheared shapes, per unit of applied shear
                        response[comp] = (np.where(kept[0], e_n[..., comp], 0).sum() / kept[0].sum()
                                       - np.where(kept[1], e_n[..., comp], 0).sum() / kept[1].sum()) / (2 * d)
                    gam[f"renoise + R_S {d:g}" + (", A" if tensor else "")][s] = \
                        (e_n - r_e)[own].mean(0) / ((g_n - r_g)[own].mean() + response) - ref
                # the same through ksbcore's own response (noise_bias="renoise_selection"), from its A_ij: it must
                # reproduce "renoise + R_S 0.03, A" above, an independent implementation
                A = ksbcore_response_matrix(*(z[k][rows][:, on] for k in ("e1", "e2", *RAW_SPINORS)))
                base = ~other[rows][:, on] & trace_ok[rows][:, on]
                response, _ = selection_response(e_n.reshape(-1, 2), A.reshape(-1, 2, 2), base.reshape(-1), 1.0)
                gam["renoise_selection (ksbcore)"][s] = (e_n - r_e)[own].mean(0) / ((g_n - r_g)[own].mean()
                                                                                   + response) - ref
            if copies is not None:
                e_ref, g_ref = e_c[own_clean].mean(0), g_c[own_clean].mean()
                for name, part in (("population", contrib), ("population: linear", contrib_lin), *smooth.items()):
                    gam[name][s] = sample_estimate(part[rows][:, on].reshape(-1, 4))[0] - ref
                for name, b in degraded.items():
                    b_e, b_g = b[rows][:, on][..., :2], b[rows][:, on][..., 2]
                    gam[name][s] = (e_n - b_e)[own].mean(0) / (g_n - b_g)[own].mean() - ref
                    gam[f"{name}, common"][s] = (e_n - b_e)[own].mean(0) / (g_n - b_g)[own].mean() - ref_common
                sub = np.stack([never[on]] * 2)
                ref_never = e_c[never[on]].mean(0) / g_c[never[on]].mean()
                gam["none: never flagged"][s] = e_n[sub].mean(0) / g_n[sub].mean() - ref_never
                if renoised is not None:
                    gam["renoise: never flagged"][s] = (e_n - r_e)[sub].mean(0) / (g_n - r_g)[sub].mean() - ref_never
                _, e_pop, g_pop = sample_estimate(contrib[rows][:, on].reshape(-1, 4))
                gam["population: e"][s] = e_pop / g_ref - ref
                gam["population: G"][s] = e_ref / g_pop - ref
                # gamma(s) of each level's whole sample (the +- copies' sums pooled), extrapolated
                levels = [(data_terms[rows][:, on], ok_data[rows][:, on])] + [
                    (copy_terms[rows][:, l][:, :, on], copy_keep[rows][:, l][:, :, on]) for l in range(len(steps))]
                g_s = [np.array([np.where(k, t[..., i], 0).sum() for i in range(2)])
                       / np.where(k, t[..., 2], 0).sum() for t, k in levels]
                gam["population: gamma(s)"][s] = np.tensordot(level_w, np.array(g_s), axes=(0, 0)) - ref
            gam["common"][s] = e_n[own].mean(0) / g_n[own].mean() - ref_common
            gam["numerator"][s] = e_n[own].mean(0) / np.stack([g_c] * 2)[own].mean() - ref_common
            gam["moments"][s] = np.stack([e_mom[on]] * 2)[own].mean(0) / np.stack([g_c] * 2)[own].mean() - ref_common
            gam["predicted"][s] = np.stack([e_pred[on]] * 2)[own].mean(0) / np.stack([g_c] * 2)[own].mean() \
                - ref_common
            for name, g in (("G: lambda", g_lam), ("G: e, mu", g_emu)):
                gam[name][s] = np.stack([e_c] * 2)[own].mean(0) / g[rows][:, on][own].mean() - ref_common
        for k in out:
            # gamma_hat(noisy) - gamma_hat(noiseless) is linear in gamma: its slope is the noise bias of m
            out[k].append(_m(gam[k] + SHEARS))
    return {k: np.array(v) for k, v in out.items()}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--psf", default="A", choices=sorted(PSFS))
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--snr", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=2000)
    ap.add_argument("--bin", default="small", choices=sorted(BINS), help="size bin (default small)")
    ap.add_argument("--noise-bias", action="store_true", help="also the second-order correction ('corrected')")
    ap.add_argument("--renoise", action="store_true",
                    help="also the re-noising extrapolation (ksbcore.renoise): the 'renoise' variants")
    ap.add_argument("--population", action="store_true",
                    help="also the sample-level extrapolation (ksbcore.renoise.sample_contributions): the "
                         "'population' variants, from copies of the realisations with the renoise copies' noise")
    ap.add_argument("--steps", default=",".join(f"{k:g}" for k in RENOISE_STEPS),
                    help="with --population: the copies' added variances (default the renoise steps)")
    ap.add_argument("--out-suffix", default="", help="appended to the results file's name")
    ap.add_argument("--copy-draws", type=int, default=1,
                    help="with --population: independent draws of the copies' noise per realisation (default 1)")
    ap.add_argument("--common-noise", action="store_true",
                    help="one noise stamp per galaxy for the four shears (shear_recovery.py --common-noise)")
    args = ap.parse_args()
    t0 = time.time()
    steps = tuple(float(k) for k in args.steps.split(","))
    rng = np.random.default_rng(args.seed)
    # the grid's ring offsets (same seed, same draw order as shear_recovery.py over all SIZES)
    offsets = {(kind, hlr, k): rng.uniform(-0.25, 0.25, 2)
               for kind, hlrs in SIZES.items() for hlr in hlrs for k in range(N_ORIENT)}
    _, chip, x, y, focus = PSFS[args.psf]
    setup = Setup(chip, x, y, focus, False, False, np.random.default_rng(args.seed + 1))
    rows = []
    print(__doc__.split("\n")[0])
    print(f"PSF {args.psf} ({PSFS[args.psf][0]}), {args.bin} galaxies, S/N {args.snr:g}, {args.pairs} pairs; "
          "m(S/N) - m(noiseless):")
    for kind, hlrs in BINS[args.bin].items():
        data = run_setup(setup, {kind: hlrs}, offsets, ["built"], noise=(args.snr, args.pairs, args.seed + 3),
                         noise_options={"noise_bias": args.noise_bias, "common_noise": args.common_noise,
                                        "renoise": args.renoise, "copies": steps if args.population else None,
                                        "copy_draws": args.copy_draws})
        noisy = data["noisy"]["built"]
        n_real = len(noisy) // len(data["shear"])
        parts = decompose(data["built"], noisy, data["shear"], n_real, data["noisy"].get("built+rn"),
                          data["noisy"].get("built+copies"), steps)
        dprime = float(np.mean(data["dprime"]))
        for name, per_pair in parts.items():
            mean, err = per_pair.mean(0), per_pair.std(0, ddof=1) / np.sqrt(len(per_pair))
            print(f"  {kind:<4} d'={dprime:.2f} {name:<10} dm1 {mean[0]:+.4f} +- {err[0]:.4f}   "
                  f"dm2 {mean[1]:+.4f} +- {err[1]:.4f}")
            rows.append({"psf": args.psf, "size_bin": args.bin, "profile": kind, "dprime_mean": dprime, "variant": name,
                         "dm1": mean[0], "dm2": mean[1], "dm1_err": err[0], "dm2_err": err[1],
                         "pairs": args.pairs, "snr": args.snr})
        n_flag = int((np.asarray(noisy["flags"]) != 0).sum())
        print(f"  {kind:<4} flagged in the noisy realisations: {n_flag} of {len(noisy)}")
        rows[-1]["n_flagged"] = n_flag
    print(f"total time {time.time() - t0:.0f} s")
    write(f"noise_bias_{args.psf}_{args.bin}" + ("_corrected" if args.noise_bias else "")
          + ("_renoise" if args.renoise else "") + ("_population" if args.population else "")
          + ("" if steps == tuple(RENOISE_STEPS) else "_steps" + "_".join(f"{k:g}" for k in steps))
          + (f"_draws{args.copy_draws}" if args.copy_draws > 1 else "")
          + (f"_{args.out_suffix}" if args.out_suffix else ""), rows,
          description="noise bias of built at S/N 20, split into flags, susceptibility, moments (centroid) and the "
          "ratio's second-order bias; corrections per galaxy and (population) at the sample level")


if __name__ == "__main__":
    main()
