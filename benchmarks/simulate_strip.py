"""Time the simulator on the full Survey Strip and print the data set's facts.

Usage::

    python benchmarks/simulate_strip.py [--pointings 28] [--workers 2] [--out DIR]

Runs :func:`ksbcore.simulate.make_sample_data` (default seed) into a
temporary directory (or ``--out``), prints the wall time, the size on disk
and the facts of :func:`ksbcore.simulate.dataset.measure_facts`: per star
field the kept stars per chip and raw <e1r>, <e2r>, <e1>, <e2>, g at
omega* = 2; per model grid the same means; galaxy counts and the small and
large fractions.
"""

import argparse
import tempfile
import time
from pathlib import Path

from ksbcore.simulate import make_sample_data
from ksbcore.simulate.dataset import measure_facts


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pointings", type=int, default=28)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out or tmp)
        t0 = time.time()
        make_sample_data(out, n_pointings=args.pointings, workers=args.workers, progress=False)
        elapsed = time.time() - t0
        size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
        print(f"{args.pointings} pointings, {args.workers} workers: {elapsed:.0f} s "
              f"(including the facts), {size / 1e6:.1f} MB")
        t1 = time.time()
        facts = measure_facts(out)
        print(f"measure_facts: {time.time() - t1:.0f} s")
    for name, f in facts["stars"].items():
        print(f"stars {name}: kept per chip {f['per_chip']}, <e1r> {f['e1r']:+.4f} <e2r> {f['e2r']:+.4f} "
              f"<e1> {f['e1']:+.4f} <e2> {f['e2']:+.4f} g {f['g']:.3f}")
    for name, f in facts["model_psf"].items():
        print(f"model {name}: n {f['n']} <e1r> {f['e1r']:+.4f} <e2r> {f['e2r']:+.4f} "
              f"<e1> {f['e1']:+.4f} <e2> {f['e2']:+.4f} g {f['g']:.3f}")
    g = facts["galaxies"]
    print(f"galaxies: {g['n']} ({g['per_chip_mean']:.1f} per chip, {g['per_chip_min']}-{g['per_chip_max']}), "
          f"small {g['small_fraction']:.3f}, large {g['large_fraction']:.3f}")


if __name__ == "__main__":
    main()
