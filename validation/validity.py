"""The validity simulation of section "validity" (fig:errors) on a WFPC2 PSF.

    python validation/validity.py [--scale 0.1] [--method improved] [--focus -1.5]

The PSF is the simulator's GalSim model of the WFPC2 optics
(:func:`ksbcore.simulate.optics.wfpc2_psf`, from Tiny Tim's numbers) at chip 2,
pixel (100, 100), as in the paper, convolved with the 1-px WF pixel response
and drawn oversampled (``--scale`` WF pixels per sample; paper 0.1), without
noise.  Prints the PSF's g and e at omega* = 2 (paper: g ~ 0.86 px, e ~
(-0.009, -0.048) for its Tiny Tim PSF), then per galaxy size d: Delta e(0)
(fig:errors a; paper |.| < 0.004 for d > 1.5 px), f(e) (fig:errors b) and
h(e) delta_e with delta_e = 0.05 (fig:errors c; paper < 0.004 for e < 0.6,
d > 1.5 px), and the time taken.
"""

import argparse
import time

import numpy as np
from study_results import write


def psf_stamp(scale, focus, chip=2, x=100.0, y=100.0, size_px=12.0):
    import galsim

    from ksbcore.simulate.optics import wfpc2_psf

    profile = galsim.Convolve(wfpc2_psf(chip, x, y, focus_um=focus), galsim.Pixel(1.0))
    n = int(round(2 * size_px / scale)) + 1
    image = profile.drawImage(nx=n, ny=n, scale=scale, method="no_pixel")
    return image.array


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scale", type=float, default=0.1, help="sample size, WF pixels (paper 0.1)")
    ap.add_argument("--method", default="improved", choices=("improved", "paper"))
    ap.add_argument("--focus", type=float, default=-1.5, help="focus, microns")
    args = ap.parse_args()

    from ksbcore.diagnostics import validity_errors

    start = time.perf_counter()
    stamp = psf_stamp(args.scale, args.focus)
    t_psf = time.perf_counter() - start
    sizes = (1.0, 1.5, 2.0, 2.5, 3.0, 4.0)
    es = np.round(np.linspace(0.0, 0.8, 9), 3)
    start = time.perf_counter()
    table = validity_errors(stamp, sizes, es, scale=args.scale, method=args.method)
    t_run = time.perf_counter() - start
    m = table.meta
    print(f"PSF: WF2 (100, 100), focus {args.focus:+.1f} um, scale {args.scale} px; "
          f"omega* = {m['omega_star']}: g = {m['g']:.3f} px, e = ({m['e1']:+.4f}, {m['e2']:+.4f})")
    print(f"method {args.method}; PSF drawn in {t_psf:.1f} s, simulation {t_run:.1f} s "
          f"({len(table) * 4} galaxies)")
    print("\n  d    omega  Delta e(0) = (de1, de2)    |Delta e(0)|")
    for d in sizes:
        row = table[table["d"] == d][0]
        print(f"{d:4.1f}  {row['omega']:5.2f}  ({row['de0_1']:+.4f}, {row['de0_2']:+.4f})        "
              f"{np.hypot(row['de0_1'], row['de0_2']):.4f}")
    for name, label in (("f", "f(e)"), ("h_delta", "h(e) * 0.05"), ("de_rms", "rms left by eq:error_model")):
        print(f"\n{label}:\n  d   " + " ".join(f"e={e:<5.2f}" for e in es))
        for d in sizes:
            sel = table["d"] == d
            print(f"{d:4.1f} " + " ".join(f"{v:+.4f} " for v in table[name][sel]))
    write(f"validity_{args.method}", table, focus_um=args.focus)


if __name__ == "__main__":
    main()
