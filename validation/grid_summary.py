"""The benchmark grid of the exact method: the per-PSF runs of ``shear_recovery.py`` in one table.

    python validation/grid_summary.py [--runs grid|nb|rn]

The grid (issue 11 section 5) is run one PSF at a time, each on 2 cores at
``nice -n 10`` (a PSF's two orientations in parallel)::

    for p in A B C D E F; do
        nice -n 10 python validation/shear_recovery.py --psfs $p --methods improved,built \\
            --noise 20 --pairs 10 --out-suffix grid$p
    done

each writing ``results/shear_recovery_snr20_grid<PSF>.ecsv``: the ``built``
method (the effective PSF built by ``ksbcore.build_psf_image`` from 100
noisy stars at random sub-pixel positions, then ``measure_deconvolved``) and
the improved chain, on every galaxy size, noiseless and at a weighted S/N of
20 (10 pairs of noise realisations ``+n, -n``: the rings cancel the shape
noise, the pairs the noise's linear terms).  This script stacks whatever
PSFs have been run into ``results/shear_recovery_grid.ecsv`` and prints the
worst ``|m|, |c|, |alpha|`` per method and size bin, the noise bias ``m(S/N
20) - m(noiseless)`` with its error (the scatter of the pairs), and the pull
rms of ``e1_err, e2_err``, against the goals.

``--runs nb`` stacks the noise-bias correction's runs instead
(``shear_recovery.py --psfs P --methods built --noise 20 --pairs 8
--noise-bias --common-noise --out-suffix nbP``, rows ``built@20`` and
``built+nb@20``) into ``results/shear_recovery_nb.ecsv``.

``--runs rn`` stacks the re-noising extrapolation's runs (``ksbcore.renoise``:
``shear_recovery.py --psfs P --methods built --noise 20 --pairs K
--noise-bias --renoise --common-noise --out-suffix rnP``, rows ``built@20``,
``built+nb@20`` and ``built+rn@20`` on the same realisations) into
``results/shear_recovery_rn.ecsv``, and prints per size bin the mean noise
bias over the PSFs, profiles and components of each variant with its error.

``--runs rs`` stacks ``noise_bias.py``'s runs with the selection's response
(``noise_bias.py --psf P --bin small --pairs 32 --noise-bias --renoise
--common-noise --out-suffix rs``, ``results/noise_bias_<P>_<bin>_corrected_renoise_rs.ecsv``)
into ``results/noise_bias_rs.ecsv`` and prints per size bin and variant the
mean over the PSFs, profiles and components of ``m(S/N 20) - m(noiseless)``,
its error, the range and the rms of the errors (``ksbcore.renoise``'s
docstring: "The selection's response to shear"); ``--suffix S`` takes the
runs made with ``--out-suffix S`` instead (e.g. another ``--seed``).

Where the noise bias comes from: ``noise_bias.py`` (the same rings split
into flags, the susceptibility's terms, the moments' bias and the ratio's
second-order bias).
"""

import argparse
from pathlib import Path

import numpy as np
from astropy.table import Table, vstack
from study_results import RESULTS, write

GOALS = {"large": 0.005, "small": 0.015}  # |m|; large also |c| <= 5e-4, |alpha| <= 0.005


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", default="grid", choices=("grid", "nb", "rn", "rs"),
                    help="which runs to stack (default grid)")
    ap.add_argument("--suffix", default="rs", help="with --runs rs: noise_bias.py's --out-suffix (default rs)")
    args = ap.parse_args()
    runs = args.runs
    if runs == "rs":
        return selection_response_summary(args.suffix)
    files = sorted(Path(RESULTS).glob(f"shear_recovery_snr20_{runs}*.ecsv"))
    if not files:
        raise SystemExit(f"no results/shear_recovery_snr20_{runs}*.ecsv yet: run them (see the docstring)")
    table = vstack([Table.read(f) for f in files], metadata_conflicts="silent")
    psfs = sorted(set(table["psf"]))
    print(f"PSFs run: {', '.join(psfs)} ({len(files)} files)")
    for method in sorted(set(table["method"])):
        for size in ("large", "small"):
            t = table[(table["method"] == method) & (table["size_bin"] == size)]
            if not len(t):
                continue
            m = np.abs(np.concatenate([t["m1"], t["m2"]])).max()
            c = np.abs(np.concatenate([t["c1"], t["c2"]])).max()
            a = np.abs(t["alpha"][t["psf_e"] > 0.05]).max() if np.any(t["psf_e"] > 0.05) else np.nan
            line = f"{method:<12} {size:<5} max|m| {m:.4f}  max|c| {c:.5f}  max|alpha| {a:.4f}"
            if "@" in method:
                bias = np.concatenate([t["noise_bias1"], t["noise_bias2"]])
                err = np.concatenate([t["m1_err"], t["m2_err"]])
                k = np.argmax(np.abs(bias))
                line += f"  worst noise bias {bias[k]:+.4f} +- {err[k]:.4f}"
                if np.isfinite(t["pull_rms1"]).any():
                    line += f"  pull rms {np.nanmin(t['pull_rms1']):.3f}-{np.nanmax(t['pull_rms1']):.3f} (e1), " \
                            f"{np.nanmin(t['pull_rms2']):.3f}-{np.nanmax(t['pull_rms2']):.3f} (e2)"
            if method.startswith("built") and "@" not in method:
                line += f"   goal |m| <= {GOALS[size]}: {'met' if m <= GOALS[size] else 'NOT met'}"
                if size == "large":
                    line += f"; |c| <= 5e-4: {'met' if c <= 5e-4 else 'NOT met'}; " \
                            f"|alpha| <= 0.005: {'met' if a <= 0.005 else 'NOT met'}"
            print(line)
            if "@" in method and runs == "rn":
                # the mean over PSFs, profiles and components (their errors independent)
                print(f"{'':<12} {size:<5} mean noise bias {bias.mean():+.4f} +- "
                      f"{np.sqrt(np.sum(err**2)) / err.size:.4f} over {err.size} (PSF, profile, component)")
    write(f"shear_recovery_{runs}", table, psfs=psfs,
          description="the exact method's benchmark grid: shear_recovery.py per PSF, stacked (grid_summary.py)"
          if runs == "grid" else "the S/N 20 noise bias of built without and with the second-order correction, "
          "per PSF, stacked (grid_summary.py --runs nb)" if runs == "nb" else "the S/N 20 noise bias of built "
          "without correction, with the second-order one and with the re-noising extrapolation, per PSF, stacked "
          "(grid_summary.py --runs rn)")


def selection_response_summary(suffix="rs"):
    """``--runs rs`` (module docstring), of the runs with ``--out-suffix suffix``."""
    files = sorted(Path(RESULTS).glob(f"noise_bias_?_*_corrected_renoise_{suffix}.ecsv"))
    if not files:
        raise SystemExit(f"no results/noise_bias_<P>_<bin>_corrected_renoise_{suffix}.ecsv yet: run them (see the "
                         "docstring)")
    table = vstack([Table.read(f) for f in files], metadata_conflicts="silent")
    for size in sorted(set(table["size_bin"])):
        t = table[table["size_bin"] == size]
        print(f"{size} galaxies, PSFs {', '.join(sorted(set(t['psf'])))}: m(S/N 20) - m(noiseless), %")
        for variant in ("total", "corrected", "renoise", "renoise: common", *sorted(
                {str(v) for v in t["variant"] if str(v).startswith(("renoise + R_S", "renoise_selection"))})):
            v = t[t["variant"] == variant]
            bias = np.concatenate([v["dm1"], v["dm2"]])
            err = np.concatenate([v["dm1_err"], v["dm2_err"]])
            print(f"  {variant:<24} mean {100 * bias.mean():+.2f} +- {100 * np.sqrt(np.sum(err**2)) / err.size:.2f}  "
                  f"range {100 * bias.min():+.2f} .. {100 * bias.max():+.2f}  "
                  f"rms error {100 * np.sqrt(np.mean(err**2)):.2f} over {err.size}")
    write(f"noise_bias_{suffix}", table, description="noise_bias.py's variants with the selection's response to shear "
          "(renoise + R_S), per PSF and size bin, stacked (grid_summary.py --runs rs)")


if __name__ == "__main__":
    main()
