"""PSF QA figures of the sample data: rho1-rho5 of both PSF-field models, residual images, m and c per method.

    python benchmarks/psf_qa.py [--data DIR] [--errors shot|jackknife] [--no-bias]

Prints, for the moment polynomial and the pixel model (ksbcore.psfqa.model_rho,
default bins of ksbcore.rho), rho1 ... rho5 (xi_+, with its error) at the
smallest separation bin that has star pairs and at the largest; the rms of the
mean normalised residual image per chip and the median chi^2 of the stars
(ksbcore.psfqa.chip_residuals); and the m, c table of the paper, improved and
exact methods on one galaxy selection (ksbcore.method_bias).  Ellipticities
are ksbcore's distortions (about twice the shear-like ones: every rho is about
4 times the shear-convention value; ksbcore.rho); first the CPU seconds of the
dashboard's on-request views (the pixel model's QA, the m, c table).  The pixel model's fit and
the exact method's run take minutes on a loaded machine (they are cached
within one run of this script).
"""

import argparse
import time

import numpy as np

from ksbcore.method_bias import method_bias
from ksbcore.params import Params
from ksbcore.pipeline import Pipeline
from ksbcore.psfqa import MODELS, chip_residuals, model_rho


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=None, help="data set directory (default: the shipped sample data)")
    parser.add_argument("--errors", default="shot", choices=("shot", "jackknife"))
    parser.add_argument("--no-bias", action="store_true", help="skip the m, c table (three full runs)")
    args = parser.parse_args(argv)
    pipe, params = Pipeline(args.data), Params()
    start = time.perf_counter()
    pipe.fitted_psf(params)
    # the dashboard's PSF QA: the moment model's at once, the pixel model's behind a button (its cost)
    for which in MODELS:
        cpu = time.process_time()
        model_rho(pipe, params, errors=args.errors, models=(which,))
        chip_residuals(pipe, params, which)
        print(f"{which} model's QA (rho, residual images{', its fit' if which == 'pixel' else ''}): "
              f"{time.process_time() - cpu:.1f} s CPU")
    rho = model_rho(pipe, params, errors=args.errors)
    print(f"rho statistics ({args.errors} errors; {rho.meta['n_stars']} stars; "
          f"{time.perf_counter() - start:.0f} s with the PSF fits)")
    for which in MODELS:
        sub = rho[rho["model"] == which]
        populated = sorted(set(np.asarray(sub["bin"])[np.asarray(sub["npairs"]) > 0].tolist()))
        for label, b in (("smallest", populated[0]), ("largest", populated[-1])):
            rows = sub[sub["bin"] == b]
            r0, r1, pairs = rows["r_min"][0], rows["r_max"][0], int(rows["npairs"][0])
            values = "  ".join(f"rho{r['rho']} {r['xip']:+.2e} +- {r['xip_err']:.1e}" for r in rows)
            print(f"  {which:6s} {label:8s} {r0:6.1f}-{r1:6.1f} px ({pairs:6d} pairs): {values}")
    print("mean normalised residual (star - model) / flux per chip")
    for which in MODELS:
        table = chip_residuals(pipe, params, which)
        for row in table:
            print(f"  {which:6s} chip {row['chip']}: {row['n']:4d} stars, rms {row['rms']:.2e} per px, "
                  f"peak |r| {np.nanmax(np.abs(row['residual'])):.2e}, median chi2 {row['median_chi2']:.2f}")
    if not args.no_bias:
        start, cpu = time.perf_counter(), time.process_time()
        bias = method_bias(pipe, params)
        print(f"m and c per method ({bias.meta['selection']}; {time.perf_counter() - start:.0f} s, "
              f"{time.process_time() - cpu:.1f} s CPU with the pixel model already fitted)")
        for row in bias:
            print(f"  {row['method']:8s} m = {row['m']:+.4f} +- {row['m_err']:.4f}  c1 = {row['c1']:+.5f} +- "
                  f"{row['c1_err']:.5f}  c2 = {row['c2']:+.5f} +- {row['c2_err']:.5f}  chi2/dof = "
                  f"{row['chi2']:.1f}/{row['dof']}  ({row['n_chips']} pointing-chips)")


if __name__ == "__main__":
    main()
