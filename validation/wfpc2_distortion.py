"""Figures of the WFPC2 camera distortion for every solution and chip.

    python validation/wfpc2_distortion.py [--step 2]

Prints, per solution and chip: the chip-mean rotated distortion ellipticity
<e1r>, <e2r> and chip-frame <e1>, <e2> (eq:epsilon_phi about the chip centre,
over the whole chip and over the unvignetted part x, y >= 50), |e| at the
corners and mid-edges, the corner displacement, the uniform skew each
solution's linear part carries, and the evaluation speed.  Paper (tab:stats):
<e1r> = 0.007, |<e2r>|, |<e>| < 0.001.
"""

import argparse
import time

import numpy as np

from ksbcore import wfpc2
from ksbcore.shapes import rotate_ellipticity
from study_results import write


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--step", type=float, default=2.0, help="grid step, pixels")
    args = ap.parse_args()
    x, y = wfpc2.chip_grid(args.step)
    unvig = ~wfpc2.vignetted(x, y)
    cx, cy = np.array([0.0, 799, 0, 799]), np.array([0.0, 0, 799, 799])
    mx, my = np.array([399.5, 399.5, 0, 799]), np.array([0.0, 799, 399.5, 399.5])
    print(f"grid step {args.step} px ({x.size} points per chip)")
    print(f"{'solution':14s} chip  <e1r>    <e1r>unvig  <e2r>     <e1>      <e2>     "
          "corner|e|      mid|e|        corner |dx|,|dy| px   skew|e|")
    rows = []
    for sol in wfpc2.SOLUTIONS:
        for chip in wfpc2.CHIPS:
            e1, e2 = wfpc2.distortion_ellipticity(chip, x, y, solution=sol)
            r1, r2 = rotate_ellipticity(e1, e2, x, y)
            ce = np.hypot(*wfpc2.distortion_ellipticity(chip, cx, cy, solution=sol))
            me = np.hypot(*wfpc2.distortion_ellipticity(chip, mx, my, solution=sol))
            xt, yt = wfpc2.corrected_position(chip, cx, cy, solution=sol)
            comp = np.abs(np.concatenate([xt - cx, yt - cy]))
            s1, s2 = wfpc2.distortion_ellipticity(chip, 399.5, 399.5, solution=sol, linear="similarity")
            rows.append({"solution": sol, "chip": chip, "wavelength_nm": wfpc2.DEFAULT_WAVELENGTH_NM,
                         "e1r": r1.mean(), "e1r_unvignetted": r1[unvig].mean(), "e2r": r2.mean(), "e1": e1.mean(),
                         "e2": e2.mean(), "corner_e_min": ce.min(), "corner_e_max": ce.max(), "mid_e_min": me.min(),
                         "mid_e_max": me.max(), "corner_shift_max_px": comp.max(),
                         "skew_e": float(np.hypot(s1[0], s2[0]))})
            print(f"{sol:14s} {chip}   {r1.mean():.5f}  {r1[unvig].mean():.5f}    {r2.mean():+.1e}  "
                  f"{e1.mean():+.1e}  {e2.mean():+.1e}  {ce.min():.4f}-{ce.max():.4f}  "
                  f"{me.min():.4f}-{me.max():.4f}  {comp.min():.2f}-{comp.max():.2f}           "
                  f"{np.hypot(s1[0], s2[0]):.1e}")
    for lam in (555.0, 606.0, 800.0, 814.0):
        e1, e2 = wfpc2.distortion_ellipticity(3, x, y, wavelength_nm=lam)
        r1, _ = rotate_ellipticity(e1, e2, x, y)
        print(f"trauger WF3 at {lam:.0f} nm: n(MgF2) = {float(wfpc2.mgf2_index(lam)):.5f}, <e1r> = {r1.mean():.5f}")
        if lam != wfpc2.DEFAULT_WAVELENGTH_NM:
            rows.append({"solution": "trauger", "chip": 3, "wavelength_nm": lam, "e1r": r1.mean(),
                         **{k: np.nan for k in rows[0] if k not in ("solution", "chip", "wavelength_nm", "e1r")}})
    write("wfpc2_distortion", rows, grid_step_px=args.step,
          description="chip means of the camera distortion ellipticity e^phi (eq:epsilon_phi) per solution")
    n = 10**6
    rng = np.random.default_rng(0)
    xs, ys = rng.uniform(0, 799, (2, n))
    t0 = time.perf_counter()
    wfpc2.distortion_matrix(2, xs, ys)
    t1 = time.perf_counter()
    wfpc2.observed_position(2, xs, ys)
    t2 = time.perf_counter()
    print(f"distortion_matrix: {n / (t1 - t0) / 1e6:.1f} M positions/s; "
          f"observed_position: {n / (t2 - t1) / 1e6:.2f} M positions/s")


if __name__ == "__main__":
    main()
