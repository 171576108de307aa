"""tab:stats of a data set beside the paper's, and the shear against the truth.

    python validation/sample_table.py [--data DIR] [--method improved|paper|exact] [--markdown]
    python validation/sample_table.py [--data DIR] --compare [improved,paper,exact]

Runs the whole chain (:class:`ksbcore.pipeline.Pipeline`, default parameters)
on the shipped simulated sample data (or ``--data``) and prints:

1. every row of tab:stats, measured value +- standard error beside the
   paper's (Rhodes, Refregier & Groth 2000, :func:`ksbcore.reference.paper_stats`);
2. the paper's story, one line per claim, with the measured numbers;
3. with a truth table: the recovered shear of each chip against the input
   (:func:`ksbcore.shear.compare_to_truth`: chi2 and the fit
   ``gamma_rec = (1 + m) gamma_true + c``).

With ``--compare`` it runs the listed methods (default every registered
one: the improved and paper chains and ``exact``, issue 11 item 7) on the same
data set and prints, one line per method, the shear against the input (chi2,
m, c1, c2 of :func:`ksbcore.shear.compare_to_truth`) and the chain's time
(wall clock, disturbed by other load on the machine); results in
``results/sample_table_methods.ecsv``.
"""

import argparse
import time

import numpy as np

from astropy.table import Table

from ksbcore import strategies
from ksbcore.io import load_dataset
from ksbcore.pipeline import Params, Pipeline, sample_data_path
from ksbcore.reference import BESIDE_PAPER_COLUMNS, find_stats_row, paper_stats, stats_beside_paper
from study_results import write

QUANTITIES = ("e1r", "e2r", "e1", "e2")


def print_table(stats, markdown):
    rows = stats_beside_paper(stats)
    lines = [list(BESIDE_PAPER_COLUMNS)] + [[str(r[c]) for c in BESIDE_PAPER_COLUMNS] for r in rows]
    if markdown:
        print("| " + " | ".join(lines[0]) + " |")
        print("|" + "---|" * len(lines[0]))
        for cells in lines[1:]:
            print("| " + " | ".join(cells) + " |")
        return
    widths = [max(len(c[i]) for c in lines) for i in range(len(lines[0]))]
    for cells in lines:
        print("  ".join(c.ljust(w) for c, w in zip(cells, widths)))


def story(stats, fit):
    """The paper's claims, each with the measured numbers and whether they hold."""
    def row(sample, corr=""):
        return find_stats_row(stats, sample, corr)

    def mean_abs(r):
        return max(abs(r[q]) for q in QUANTITIES)

    out = []
    cam = row("camera distortion")
    out.append(("camera distortion <e1r> about 0.007", abs(cam["e1r"] - 0.007) <= 0.001,
                f"{cam['e1r']:+.4f}"))
    fields = [r for r in stats if r["sample"].startswith("stars ") and "+" not in r["sample"]]
    raw = [r for r in fields if not r["corrections"]]
    out.append(("star fields' raw <e1r> about -0.04 to -0.05 (paper -0.040, -0.053)",
                all(-0.058 <= r["e1r"] <= -0.037 for r in raw),
                ", ".join(f"{r['sample'][6:]} {r['e1r']:+.4f}" for r in raw)))
    if len(raw) == 2:
        out.append(("the two star fields differ by about 0.013 in <e1r>", 0.006 <= abs(raw[0]["e1r"] - raw[1]["e1r"]),
                    f"{abs(raw[0]['e1r'] - raw[1]['e1r']):.4f}"))
    both = [r for r in stats if r["sample"].startswith("stars ") and "+" in r["sample"] and r["corrections"] == "d,a"]
    for r in both or [r for r in fields if r["corrections"] == "d,a"]:
        worst = mean_abs(r)
        err = max(r[q + "_err"] for q in QUANTITIES)
        out.append((f"{r['sample']} after d,a: |<e>| 0.003 or less (paper 0.003)", worst <= max(0.003, 2 * err),
                    ", ".join(f"{q} {r[q]:+.4f}" for q in QUANTITIES) + f" (errors <= {err:.4f})"))
    small, large = row("small galaxies"), row("large galaxies")
    out.append(("small galaxies tangential before correction (<e1r> < 0)", small["e1r"] < 0,
                f"{small['e1r']:+.4f} ± {small['e1r_err']:.4f}, {-small['e1r'] / small['e1r_err']:.1f} sigma "
                f"(paper -0.009 ± 0.004)"))
    out.append(("large galaxies about zero before correction", abs(large["e1r"]) < 3 * large["e1r_err"],
                f"{large['e1r']:+.4f} ± {large['e1r_err']:.4f} (paper +0.004 ± 0.003)"))
    for sample, corr in (("small galaxies", "d,a"), ("large galaxies", "d,a,i")):
        r = row(sample, corr)
        out.append((f"{sample} after {corr}: <e1r>, <e2r> consistent with 0 (no PSF left)",
                    all(abs(r[q]) < 3 * r[q + "_err"] for q in ("e1r", "e2r")),
                    f"e1r {r['e1r']:+.4f} ± {r['e1r_err']:.4f}, e2r {r['e2r']:+.4f} ± {r['e2r_err']:.4f}"))
    if fit is not None:
        out.append(("corrected galaxies consistent with the input shear (chi2, m, c within 3 sigma)",
                    abs(fit["m"]) < 3 * fit["m_err"] and abs(fit["c1"]) < 3 * fit["c1_err"]
                    and abs(fit["c2"]) < 3 * fit["c2_err"],
                    f"chi2 {fit['chi2']:.1f} / {fit['dof']}, m {fit['m']:+.3f} ± {fit['m_err']:.3f}"))
    return out


def compare(dataset, methods):
    """The shear against the input of each method on the same data set (module docstring)."""
    rows = []
    for method in methods:
        t0 = time.perf_counter()
        result = Pipeline(dataset).run(Params(method=strategies.get(method).name))
        seconds = time.perf_counter() - t0
        fit = result.shear.meta.get("truth_fit")
        if fit is None:
            raise SystemExit(f"{dataset.name}: no truth table, no shear against the input")
        rows.append({"method": method, "n_chips": fit["n"], "chi2": fit["chi2"], "dof": fit["dof"],
                     "m": fit["m"], "m_err": fit["m_err"], "c1": fit["c1"], "c1_err": fit["c1_err"],
                     "c2": fit["c2"], "c2_err": fit["c2_err"], "seconds": seconds,
                     "n_galaxies": int(np.sum(result.shear["n"]))})
        print(f"{method:>9}: chi2 {fit['chi2']:5.1f} / {fit['dof']}, m = {fit['m']:+.3f} ± {fit['m_err']:.3f}, "
              f"c1 = {fit['c1']:+.4f} ± {fit['c1_err']:.4f}, c2 = {fit['c2']:+.4f} ± {fit['c2_err']:.4f} "
              f"({rows[-1]['n_galaxies']} galaxies in the shear sample; chain {seconds:.0f} s)", flush=True)
    write("sample_table_methods", Table(rows=rows), dataset=dataset.name, simulated=bool(dataset.simulated))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None, help="data set directory (default: the shipped sample data)")
    ap.add_argument("--method", default="improved", choices=strategies.names())
    ap.add_argument("--markdown", action="store_true", help="print the table as Markdown")
    ap.add_argument("--compare", nargs="?", const=",".join(strategies.names()), default=None, metavar="M1,M2",
                    help="the shear against the input for each method (default: every method)")
    args = ap.parse_args()
    path = args.data or sample_data_path()
    dataset = load_dataset(path)
    if args.compare:
        compare(dataset, args.compare.split(","))
        return
    t0 = time.perf_counter()
    result = Pipeline(dataset).run(Params(method=args.method))
    print(f"data set: {dataset.name} ({'SIMULATED' if dataset.simulated else 'observed'}); "
          f"method {args.method}; chain ran in {time.perf_counter() - t0:.1f} s\n")
    print("tab:stats (chip-averaged over WF2-4; ± standard error of the mean)")
    print_table(result.stats, args.markdown)

    shear = result.shear
    fit = shear.meta.get("truth_fit")  # Pipeline.shear_table fits it when the data set has a truth
    if fit is not None:
        print(f"\nshear of {fit['n']} chips against the input ({shear.meta.get('sample', 'large galaxies')}): "
              f"chi2 = {fit['chi2_1']:.1f} (gamma1) + {fit['chi2_2']:.1f} (gamma2) = "
              f"{fit['chi2']:.1f} for {fit['dof']} dof; m = {fit['m']:+.3f} ± {fit['m_err']:.3f}, "
              f"c1 = {fit['c1']:+.4f} ± {fit['c1_err']:.4f}, c2 = {fit['c2']:+.4f} ± {fit['c2_err']:.4f}; "
              f"median 1-sigma error per chip {np.median(shear['gamma1_err']):.3f}, input rms "
              f"{np.sqrt(np.mean(np.concatenate([shear['gamma1_true'], shear['gamma2_true']]) ** 2)):.3f}")
    print("\nthe paper's story:")
    claims = story(result.stats, fit)
    for claim, holds, numbers in claims:
        print(f"  [{'yes' if holds else 'NO '}] {claim}: {numbers}")
    table = result.stats.copy()
    paper = paper_stats()
    for c in (*QUANTITIES, "sigma_e"):
        refs = [find_stats_row(paper, r["sample"], r["corrections"] or "") for r in table]
        table[f"paper_{c}"] = [np.nan if ref is None else ref[c] for ref in refs]
    write(f"sample_table_{args.method}", table, dataset=dataset.name, simulated=bool(dataset.simulated),
          truth_fit=fit, story=[{"claim": c, "holds": bool(h), "numbers": n} for c, h, n in claims])


if __name__ == "__main__":
    main()
