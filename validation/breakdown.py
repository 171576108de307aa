"""Where the moment corrections break down: the chain against the exact answer (ksbcore.resolution).

    python validation/breakdown.py [--quick]
    python validation/breakdown.py --sample-data

Elliptical Gaussian galaxies, lensed by gamma = (0.05, 0), in elliptical
Gaussian PSFs, rendered at pixel centres without noise and corrected by the
improved moment chain (:func:`ksbcore.whatif.what_if`, the teaching view's
galaxy), over PSF size g (px), galaxy size d / g, galaxy ellipticity |e| and
position angle (0, 45, 90 deg from the PSF's major axis; 2700 galaxies, some 10 minutes), PSF ellipticity
|e^p|.  For each: ``|Delta e|``, the error of the corrected ellipticity
against the closed form (``e_true`` of section "validity": the exact
``omega_g``-weighted ellipticity), the resolution ``R``, the error
:func:`ksbcore.resolution.predicted_error` predicts, whether the galaxy is
flagged ``MOMENT_BREAKDOWN``, and the error of the ring-of-4 shear estimate
``<e>/G`` (eq:gamma_epsilon) against the input shear.

Prints the fit of the sampled PSF's radius bias ``b(g)`` and its ellipticity
bias in units of ``b`` (the star alone),
then, for the tolerance ``|Delta e| > ksbcore.resolution.TOLERANCE``, how well
the flag separates the galaxies beyond it from those within it (flagged and
beyond / flagged and within / missed / passed), the same for a scan of the
constants ``A0, A1, C``, for thresholds on ``X = |e^p|^2 (1/R - 1)``
alone and on ``R`` alone; writes every galaxy to ``results/breakdown.ecsv``
with those tables in its metadata.

``--sample-data`` instead evaluates the flag on the shipped sample data's
galaxies (``ksbcore run``'s chain, default parameters; the pipeline does not
set the bit): how many of each size subsample it would flag, and the shear
against the input (``compare_to_truth``: m, c, chi2) with and without them;
written to ``results/breakdown_sample.ecsv``.
"""

import argparse
import itertools

import numpy as np
from study_results import write

from ksbcore import resolution as res
from ksbcore.whatif import what_if

GAMMA = (0.05, 0.0)


def grid(quick):
    if quick:
        return (0.7, 0.9, 3.0), (0.1, 0.3, 1.0, 2.0), (0.0, 0.4, 0.8), (0.0, 0.1), (0.0, 45.0)
    return ((0.6, 0.7, 0.8, 0.9, 1.5, 3.0), (0.1, 0.2, 0.3, 0.5, 0.7, 1.0, 1.5, 2.0, 3.0),
            (0.0, 0.3, 0.6, 0.8), (0.0, 0.05, 0.1, 0.2, 0.3), (0.0, 45.0, 90.0))


def run(quick):
    rows = []
    for g, ratio, e, ep, angle in itertools.product(*grid(quick)):
        if e == 0 and angle != 0:
            continue  # a round galaxy has no position angle
        turn = np.radians(2 * angle)
        out = what_if(ratio * g, (e * np.cos(turn), e * np.sin(turn)), g, (ep, 0.0), GAMMA)
        last = out["stages"][-1]
        de = float(np.hypot(last["e1"] - last["e1_ideal"], last["e2"] - last["e2_ideal"]))
        ring = out["shear"][1]
        values = dict(g=g, d_over_g=ratio, e=e, angle=angle, e_psf=ep, omega=out["omega"],
                      e_corrected=float(np.hypot(last["e1"], last["e2"])), g_star=float(out["psf"]["g"][0]),
                      R=out["resolution"], predicted=out["predicted_error"], de=de,
                      dgamma1=float(ring["gamma1_error"]))
        # four significant digits are plenty for these figures and keep the file small
        rows.append({k: float(f"{v:.4g}") for k, v in values.items()} | {"flagged": out["breakdown"]})
    return rows


def separation(values, beyond, flag_above, thresholds):
    """Rows (threshold, flagged & beyond, flagged & within, missed, passed)."""
    out = []
    for t in thresholds:
        flagged = values > t if flag_above else values < t
        out.append((t, int((flagged & beyond).sum()), int((flagged & ~beyond).sum()),
                    int((~flagged & beyond).sum()), int((~flagged & ~beyond).sum())))
    return out


def show(name, rows):
    print(f"\n{name:>10}  flagged&beyond  flagged&within  missed  passed")
    for t, fb, fw, miss, ok in rows:
        print(f"{t:>10.4g}  {fb:>14d}  {fw:>14d}  {miss:>6d}  {ok:>6d}")


def sampling_fit():
    """The star's measured radius and ellipticity against the true ones: ``b = 1 -
    g_measured / g`` (round star), the least-squares line of ``ln b`` against ``g^2``,
    and the relative ellipticity bias ``|e^p|_measured / |e^p| - 1`` at ``|e^p| = 0.1``
    in units of ``b``."""
    gs = np.round(np.arange(0.4, 1.01, 0.05), 2)
    b = np.array([1 - float(what_if(g, (0.0, 0.0), g, (0.0, 0.0), (0.0, 0.0))["psf"]["g"][0]) / g for g in gs])
    slope, intercept = np.polyfit(gs**2, np.log(b), 1)
    be = np.array([float(what_if(g, (0.0, 0.0), g, (0.1, 0.0), (0.0, 0.0))["psf"]["e1"][0]) / 0.1 - 1 for g in gs])
    return gs, b, float(np.exp(intercept)), float(-slope), be


def sample_data():
    from ksbcore import flags as F
    from ksbcore.pipeline import Params, Pipeline
    from ksbcore.shear import shear_table

    pipeline = Pipeline()
    params = pipeline.resolve(Params())
    galaxies = pipeline.run(params).galaxies
    R, predicted, bits = res.table_breakdown(galaxies, d2="d2_final", e1="e1_dai", e2="e2_dai")
    good = (np.asarray(galaxies["flags"]) & F.BAD_MOMENTS) == 0
    print(f"sample data: {int(good.sum())} measured galaxies, {int((bits[good] != 0).sum())} flagged "
          f"MOMENT_BREAKDOWN; PSF g {np.nanmin(galaxies['psf_g']):.3f} - {np.nanmax(galaxies['psf_g']):.3f} px")
    rows = []
    truth = pipeline.dataset.read_truth()
    for sample in ("small", "large", "all"):
        members = good if sample == "all" else np.asarray(galaxies[sample], bool)
        print(f"{sample:>5}: {int(members.sum())} galaxies, {int((bits[members] != 0).sum())} flagged, "
              f"R median {np.nanmedian(R[members]):.3f} (5th percentile {np.nanpercentile(R[members], 5):.3f}), "
              f"predicted |Delta e| 95th percentile {np.nanpercentile(predicted[members], 95):.4f}")
        for label, table in (("all", galaxies), ("flagged removed", galaxies[bits == 0])):
            shear = shear_table(table, chips=params.chips, e_max=params.e_max, sample=sample, truth=truth)
            fit = shear.meta["truth_fit"]
            rows.append(dict(sample=sample, galaxies=label, n=int(np.sum(shear["n"])), m=fit["m"],
                             m_err=fit["m_err"], c1=fit["c1"], c2=fit["c2"], chi2=fit["chi2"], dof=fit["dof"]))
            r = rows[-1]
            print(f"       shear, {label:>15}: n = {r['n']}, m = {r['m']:+.4f} +- {r['m_err']:.4f}, "
                  f"c = ({r['c1']:+.4f}, {r['c2']:+.4f}), chi2 = {r['chi2']:.1f} / {r['dof']}")
    write("breakdown_sample", rows, tolerance=res.TOLERANCE)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a small grid (seconds), for a look")
    ap.add_argument("--sample-data", action="store_true", help="the flag on the shipped sample data instead")
    args = ap.parse_args()
    if args.sample_data:
        sample_data()
        return
    gs, b, b0, b1, be = sampling_fit()
    print(f"PSF radius bias of a star sampled at pixel centres, b = 1 - g_measured / g: fit "
          f"b = {b0:.3g} exp(-{b1:.3g} g^2) (ksbcore.resolution: B0 = {res.B0}, B1 = {res.B1}); "
          f"its |e^p| comes out too large by {(be / b)[gs <= 0.7].min():.1f} b to {(be / b)[gs <= 0.7].max():.1f} b "
          f"for g <= 0.7 px (ksbcore.resolution: C = {res.C})")
    print("  g        " + " ".join(f"{v:>8.2f}" for v in gs))
    print("  b        " + " ".join(f"{v:8.1e}" for v in b))
    print("  fit      " + " ".join(f"{v:8.1e}" for v in res.sampling_bias(gs)))
    print("  e bias/b " + " ".join(f"{v:8.2f}" for v in be / b))

    rows = run(args.quick)
    col = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    de, R = col["de"], col["R"]
    beyond = de > res.TOLERANCE
    flagged = col["flagged"]
    print(f"\n{len(rows)} galaxies, gamma = {GAMMA}, tolerance |Delta e| > {res.TOLERANCE}: "
          f"{int(beyond.sum())} beyond; the flag (predicted error > tolerance, A0 = {res.A0}, A1 = {res.A1}): "
          f"{int((flagged & beyond).sum())} flagged and beyond, {int((flagged & ~beyond).sum())} flagged and "
          f"within, {int((~flagged & beyond).sum())} missed, {int((~flagged & ~beyond).sum())} passed")
    print(f"largest |Delta e| not flagged: {de[~flagged].max():.4f}; flagged and within: |Delta e| "
          f"median {np.median(de[flagged & ~beyond]) if (flagged & ~beyond).any() else np.nan:.4f}")
    ep, e, g = col["e_psf"], col["e_corrected"], col["g_star"]  # what the flag sees
    scan = []
    for a0, a1, c in itertools.product((0.02, 0.03, 0.04), (0.1, 0.2, 0.3), (0.0, 5.0, 10.0)):
        growth = 1 / R - 1
        pred = growth * (ep**2 * (a0 + a1 * e) + (2 * e + c * ep) * res.sampling_bias(g))
        f = pred > res.TOLERANCE
        scan.append((a0, a1, c, int((f & beyond).sum()), int((f & ~beyond).sum()), int((~f & beyond).sum()),
                     int((~f & ~beyond).sum())))
    print("\n  A0    A1     C  flagged&beyond  flagged&within  missed  passed")
    for a0, a1, c, fb, fw, miss, ok in scan:
        print(f"{a0:4.2f}  {a1:4.2f}  {c:4.1f}  {fb:>14d}  {fw:>14d}  {miss:>6d}  {ok:>6d}")
    X = ep**2 * (1 / R - 1)
    by_x = separation(X, beyond, True, (0.02, 0.05, 0.1, 0.2, 0.5))
    by_r = separation(R, beyond, False, (0.02, 0.05, 0.1, 0.2, 0.3))
    show("X >", by_x)
    show("R <", by_r)
    print(f"\nround PSF (|e^p| = 0), g >= 0.8 px: largest |Delta e| {de[(ep == 0) & (col['g'] >= 0.8)].max():.2e} "
          f"down to R = {R[ep == 0].min():.4f}")
    print("\n|Delta e| (largest over e and angle) by d/g (rows) and |e^p| (columns), g = 0.9 px:")
    g0 = col["g"] == 0.9
    eps = sorted(set(ep))
    print("  d/g  " + " ".join(f"{v:>8.2f}" for v in eps))
    for q in sorted(set(col["d_over_g"])):
        sel = g0 & (col["d_over_g"] == q)
        print(f"{q:5.1f}  " + " ".join(f"{de[sel & (ep == v)].max():8.4f}" for v in eps))
    write("breakdown" + ("_quick" if args.quick else ""), rows, tolerance=res.TOLERANCE, A0=res.A0, A1=res.A1,
          B0=res.B0, B1=res.B1, C=res.C,
          sampling_fit=dict(g=gs.tolist(), b=b.tolist(), B0=b0, B1=b1, e_bias=be.tolist()),
          separation_by_A=[list(r) for r in scan], separation_by_X=[list(r) for r in by_x],
          separation_by_R=[list(r) for r in by_r],
          separation_columns=["threshold(s) (A0, A1, C for separation_by_A)", "flagged_beyond", "flagged_within",
                              "missed", "passed"],
          gamma=list(GAMMA))


if __name__ == "__main__":
    main()
