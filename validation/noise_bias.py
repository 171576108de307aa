"""Where the noise bias of the exact method at S/N 20 comes from (issue 11 section 5).

    python validation/noise_bias.py [--psf A] [--bin small|large] [--pairs 8] [--snr 20] [--noise-bias]
                                    [--renoise] [--common-noise]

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
Results: ``results/noise_bias_<PSF>_<bin>[_corrected][_renoise].ecsv``.
"""

import argparse
import time

import numpy as np
from recovery_setup import N_ORIENT, PSFS, SHEARS, SIZES, Setup
from shear_recovery import run_setup
from study_results import write

#: the hlr whose rings fall in each size bin (the grid's log: 1 < d' < 1.5 small, d' > 1.5 large)
BINS = {"small": {"exp": (1.0, 1.4, 2.0), "deV": (0.9, 1.4)}, "large": {"exp": (3.0,), "deV": (2.0, 3.0, 4.5)}}


def _m(gamma):
    """m per component from gamma_hat (4, 2) over SHEARS."""
    return np.array([np.polyfit(SHEARS[:, k], gamma[:, k], 1)[0] - 1 for k in range(2)])


def _susceptibility(t):
    e1, e2 = t["e1"], t["e2"]
    return 2.0 - (e1**2 + e2**2) - 0.5 * t["lam"] - 0.5 * (e1 * t["mu1"] + e2 * t["mu2"])


def _columns(table):
    return {c: np.asarray(table[c], float) for c in ("e1", "e2", "lam", "mu1", "mu2", "j11", "j22", "j12")}


def decompose(clean, noisy, shear_index, n_real, renoised=None):
    """m of every variant (module docstring) per noise pair: dict name -> (pairs, 2); ``renoised``
    (the same realisations measured with ``noise_bias="renoise"``) adds the "renoise" variants."""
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
    ap.add_argument("--common-noise", action="store_true",
                    help="one noise stamp per galaxy for the four shears (shear_recovery.py --common-noise)")
    args = ap.parse_args()
    t0 = time.time()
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
                                        "renoise": args.renoise})
        noisy = data["noisy"]["built"]
        n_real = len(noisy) // len(data["shear"])
        parts = decompose(data["built"], noisy, data["shear"], n_real, data["noisy"].get("built+rn"))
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
          + ("_renoise" if args.renoise else ""), rows, description="noise bias of built at S/N 20, small galaxies, split "
          "into flags, susceptibility, moments (centroid) and the ratio's second-order bias")


if __name__ == "__main__":
    main()
