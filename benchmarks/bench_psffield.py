"""Speed and behaviour of the per-chip PSF moment fits (ksbcore.psffield).

    python benchmarks/bench_psffield.py [--stars 160] [--sigma 0.01]

A synthetic field per WF chip: each of the eight PSF moments is a random
5th-order polynomial in chip position (a 0.89 px PSF with ~10 % variations),
plus Gaussian noise ``sigma`` (relative to each moment's base value) on
``--stars`` stars per chip (the paper has ~160), with 3 % of stars made
outliers at 20 sigma.  Prints the fit and evaluation times, how many outliers
the clipping finds, the order chosen by cross-validation, and the held-out
and in-sample rms against the noise.
"""

import argparse
import time

import numpy as np
from astropy.table import Table

from ksbcore import flags as fl
from ksbcore.psf import PSF_COLUMNS
from ksbcore.psffield import PSFFieldModel, polynomial_terms, select_order

BASE = dict(zip(PSF_COLUMNS, (0.80, 0.02, 0.78, 1.9, 0.05, 0.62, 0.04, 1.8)))


def field(rng, n, sigma, outlier_frac):
    cols = {"x": [], "y": [], "chip": []}
    for chip in (2, 3, 4):
        x, y = rng.uniform(0, 799, (2, n))
        cols["x"].append(x), cols["y"].append(y), cols["chip"].append(np.full(n, chip))
    t = Table({k: np.concatenate(v) for k, v in cols.items()})
    u, v = (np.asarray(t["x"]) - 399.5) / 399.5, (np.asarray(t["y"]) - 399.5) / 399.5
    truth = {}
    for c, base in BASE.items():
        val = np.zeros(len(t))
        for chip in (2, 3, 4):
            sel = np.asarray(t["chip"]) == chip
            coef = {pq: 0.1 * base / (1 + sum(pq)) * rng.normal() for pq in polynomial_terms(5)}
            coef[(0, 0)] = base
            val[sel] = sum(a * u[sel] ** p * v[sel] ** q for (p, q), a in coef.items())
        truth[c] = val
        t[c] = val + sigma * abs(base) * rng.normal(size=len(t))
    bad = rng.choice(len(t), int(outlier_frac * len(t)), replace=False)
    for i in bad:
        c = rng.choice(PSF_COLUMNS)
        t[c][i] += 20 * sigma * abs(BASE[c]) * rng.choice([-1, 1])
    t["flags"] = np.zeros(len(t), dtype=np.int64)
    return t, truth, bad


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stars", type=int, default=160, help="stars per chip")
    ap.add_argument("--sigma", type=float, default=0.01, help="relative noise per moment")
    args = ap.parse_args()
    rng = np.random.default_rng(2000)
    t, truth, bad = field(rng, args.stars, args.sigma, 0.03)

    t0 = time.perf_counter()
    model = PSFFieldModel.fit(t, order=5, clip_sigma=4.0)
    t1 = time.perf_counter()
    xs, ys = rng.uniform(0, 799, (2, 100_000))
    model.evaluate(rng.integers(2, 5, xs.size), xs, ys)
    t2 = time.perf_counter()
    cv = model.cross_validate(k=5, rng=1)
    t3 = time.perf_counter()
    rejected = (np.asarray(model.stars["flags"]) & fl.STAR_REJECTED) != 0
    print(f"{len(t)} stars on 3 chips, order 5 (21 terms), clip 4 sigma: fit {1e3 * (t1 - t0):.1f} ms, "
          f"evaluate 1e5 positions {1e3 * (t2 - t1):.1f} ms, 5-fold CV {1e3 * (t3 - t2):.1f} ms")
    print(f"outliers injected {bad.size}, rejected {rejected[bad].sum()}, "
          f"good stars rejected {rejected.sum() - rejected[bad].sum()}")
    used = np.asarray(model.stars["used"])
    res = model.residuals()
    print("component  noise     held-out rms  in-sample rms  model-truth rms")
    ev = model.evaluate(t["chip"], t["x"], t["y"])
    for c in PSF_COLUMNS:
        noise = args.sigma * abs(BASE[c])
        ho = np.sqrt(np.nanmean(np.asarray(cv["d" + c])[used] ** 2))
        ins = np.sqrt(np.mean(np.asarray(res["d" + c])[used] ** 2))
        mt = np.sqrt(np.mean((np.asarray(ev[c]) - truth[c]) ** 2))
        print(f"{c:9s}  {noise:.2e}  {ho:.2e}      {ins:.2e}       {mt:.2e}")
    best, scores = select_order(t, orders=range(0, 8), clip_sigma=4.0, k=5, rng=1)
    print("order  score (held-out MSE / variance)")
    for row in scores:
        print(f"  {row['order']}    {row['score']:.4f} +- {row['score_err']:.4f}")
    print(f"chosen order (one-standard-error rule): {best}")


if __name__ == "__main__":
    main()
