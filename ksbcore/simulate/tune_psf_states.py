"""Fit the radial astigmatism of the simulated star fields to the paper's <e1r>.

The paper's raw star moments at omega* = 2 give chip-averaged rotated
ellipticities of -0.040 (M4) and -0.053 (NGC 6572) (tab:stats).  The
simulator's star fields have a PSFState with a focus offset and a radial
astigmatism ``A`` (:class:`ksbcore.simulate.optics.PSFState`); <e1r> is
close to linear in ``A``, so two trial values per field give the ``A`` that
hits the target.  The stars, their noise and the selection are exactly those
of ``make_sample_data`` (same seeds); only the PSF changes.

Usage::

    python -m ksbcore.simulate.tune_psf_states [--workers 2] [--trials M4:0.0053,NGC6572:0.0102]

Prints, per field and trial, <e1r>, <e1>, <e2>, g and the kept stars per
chip, then the fitted ``A`` and a check run with it.

This fits one draw of stars, so it also fits that draw's scatter (about
0.004 in <e1r>).  The shipped states were fitted on the earlier draw of 280
stars per chip; the README of the sample data gives the true (noiseless)
<e1r> they produce beside the measured one.
"""

import argparse
import time
from multiprocessing import get_context

import numpy as np
from astropy.table import vstack

from ksbcore.moments import measure_moments
from ksbcore.params import Params
from ksbcore.selection import select_stars
from ksbcore.psf import psf_moments
from ksbcore.shapes import rotate_ellipticity
from ksbcore.simulate.fields import DEFAULT_SEED, STAR_FIELDS, SimConfig, _KIND_STARS, _rng, star_field_chip
from ksbcore.simulate.optics import PSFState

TARGETS = {"M4": -0.040, "NGC6572": -0.053}


def one_chip(args):
    name, focus, amp, chip = args
    _, detector = STAR_FIELDS[name]
    index = list(STAR_FIELDS).index(name) + 1
    state = PSFState(name, focus_um=focus, radial_astig_waves=amp)
    rng = _rng(DEFAULT_SEED, _KIND_STARS, index, chip)
    data, cat, _ = star_field_chip(chip, state, detector, rng, SimConfig())
    noise = 1.4826 * np.median(np.abs(data[::2, ::2] - np.median(data[::2, ::2])))
    m = measure_moments(data, cat["x"], cat["y"], 2.0, variance=noise ** 2)
    meta = {"saturation_dn": detector.saturation_dn - detector.sky_dn}
    flags, _ = select_stars(m, cat, {chip: data}, Params(), meta)
    m = m[flags == 0]
    m["chip"] = np.full(len(m), chip)
    return (name, focus, amp, chip), m


def summarise(tables):
    m = vstack(tables)
    e1r, _ = rotate_ellipticity(m["e1"], m["e2"], m["x"], m["y"])
    g = np.asarray(psf_moments(m, 2.0, method="paper")["g"])
    per_chip = [int(np.sum(m["chip"] == c)) for c in (2, 3, 4)]
    return float(np.mean(e1r)), float(np.mean(m["e1"])), float(np.mean(m["e2"])), float(np.nanmedian(g)), per_chip


def run(trials, workers):
    tasks = [(name, focus, amp, chip) for name, focus, amp in trials for chip in (2, 3, 4)]
    with get_context("fork").Pool(workers) as pool:
        results = dict(pool.map(one_chip, tasks))
    out = {}
    for name, focus, amp in trials:
        s = summarise([results[(name, focus, amp, c)] for c in (2, 3, 4)])
        out[(name, focus, amp)] = s
        print(f"{name:8s} focus {focus:+.2f} A {amp:+.4f}: <e1r> {s[0]:+.4f} <e1> {s[1]:+.4f} "
              f"<e2> {s[2]:+.4f} g {s[3]:.3f} kept/chip {s[4]}", flush=True)
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--step", type=float, default=0.006, help="second trial A, waves")
    parser.add_argument("--trials", default=None,
                        help="only evaluate these, e.g. 'M4:0.0044,NGC6572:0.0102' (field:A, the field's focus)")
    args = parser.parse_args()
    t0 = time.time()
    if args.trials:
        trials = []
        for item in args.trials.split(","):
            name, amp = item.split(":")
            trials.append((name, STAR_FIELDS[name][0].focus_um, float(amp)))
        run(trials, args.workers)
        print(f"total {time.time() - t0:.0f} s")
        return
    trials = []
    for name, (state, _) in STAR_FIELDS.items():
        trials += [(name, state.focus_um, 0.0), (name, state.focus_um, args.step)]
    first = run(trials, args.workers)
    fitted = []
    for name, (state, _) in STAR_FIELDS.items():
        e0 = first[(name, state.focus_um, 0.0)][0]
        e1 = first[(name, state.focus_um, args.step)][0]
        amp = args.step * (TARGETS[name] - e0) / (e1 - e0)
        print(f"{name}: A = {amp:+.5f} waves for <e1r> = {TARGETS[name]}")
        fitted.append((name, state.focus_um, round(amp, 4)))
    run(fitted, args.workers)
    print(f"total {time.time() - t0:.0f} s")


if __name__ == "__main__":
    main()
