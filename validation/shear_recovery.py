"""Shear recovery of the RRG chain on GalSim galaxies in the WFPC2 optical PSF.

    python validation/shear_recovery.py [--camera] [--quick] [--psfs A,B,C,D]

What it does
    Exponential and de Vaucouleurs galaxies (intrinsic distortion |e| = 0.3, rings
    of 8 orientations, each at a random sub-pixel offset plus the four
    half-pixel phases (which cancel the aliasing of pixel sums), the same for
    every shear) are sheared by four shears (+-0.02..+-0.05 on both components),
    convolved with the WFPC2 optical PSF of :mod:`ksbcore.simulate.optics`
    (GalSim ``OpticalPSF`` from Tiny Tim's Zernikes, obscuration 0.33, 4 struts,
    F814W at 800 nm), drawn with the WF pixel and convolved with the 3x3
    charge-diffusion kernel, without noise.  With ``--camera`` the camera
    distortion of ``ksbcore.wfpc2`` at the PSF's chip position is applied to the
    galaxies and the stars and corrected (stage d).  Star stamps of the same PSF
    (on a 4 x 4 grid of sub-pixel phases) are measured with ``measure_moments`` at omega* = 2 px;
    their mean moments, inverted with ``psf_moments`` (and camera-corrected), are
    the PSF of every galaxy.  Each galaxy is measured at
    ``omega = max(2, r_half')`` with ``r_half'`` the half-light radius of the same
    galaxy, round and unsheared, after the PSF (a shear-independent size, standing
    in for the paper's sqrt(A/pi)).

    Every PSF is run twice, as is and rotated by 90 degrees (``e^p -> -e^p``), so
    that the additive bias splits into a PSF leakage and the rest:
    ``gamma_hat = (1 + m) gamma + c`` fitted per component over the four shears
    and both orientations (m, c), and ``alpha = (c(+) - c(-)) . e^p / (2 |e^p|^2)``.
    ``gamma_hat = <e>/G`` over the galaxies of a size bin (G of eq:epsilon_gamma
    from the same galaxies); GalSim's KSB: the mean of its per-galaxy shear
    estimates on identical stamps (with the star stamp as PSF image; it has no
    camera correction, so with ``--camera`` its c includes the camera shear).

Methods
    ``paper``     -- psf_moments(method="paper") (eq:pij_correction series) and
                     correct(method="paper") (eq:jijkl_correction).
    ``improved``  -- exact Gaussian inversion of the star moments at omega* and
                     the exact isotropic fourth-order correction (the defaults).
    ``impr@w``    -- as improved, with the star moments measured at each
                     galaxy's own omega (psf_moments at omega* = omega): the
                     weighted PSF moments of the HST PSF depend on the weight.
    ``exact``     -- ksbcore.deconvolve: the intrinsic moments at omega_t =
                     omega_g measured through kernels K with K * p = f w_{omega_t}
                     for the actual PSF p (interlaced from the 4 x 4 star phases)
                     and, with --camera, the camera map in the kernel, replacing
                     stages d, a and i; then shear.
    ``built``     -- the exact correction as a user runs it: the effective PSF
                     built by ``ksbcore.build_psf_image`` from N_STARS stars
                     at random sub-pixel positions with pixel noise (not an
                     interlaced grid, not the true PSF), then
                     ``ksbcore.measure_deconvolved`` at omega_t = sqrt(omega^2
                     + g^2) and, with --camera, stage d; then shear.
    ``KSB``       -- galsim.hsm.EstimateShear(shear_est="KSB"), the star stamp
                     centred on a pixel corner as PSF image (hsm's adaptive
                     moments collapse on a WF star centred on a pixel).

Results of the default run (598 s on 2 cores; worst over the 4 PSFs and both
profiles; alpha over the PSFs with |e^p| > 0.05):
    method     large d' > 1.5: m          small 1 < d' < 1.5: m     |alpha|
    paper      -17% .. -23%               -3% .. -16%               <= 0.054
    improved   -2.2% .. -6.9%             +5.7% .. +14.6%           <= 0.020
    impr@w     +1.6% .. +6.4%             +6.7% .. +19.6%           <= 0.016
    exact      +0.01% .. +0.04%           +0.07% .. +0.16%          <= 1e-4
    KSB        +2.7% .. +35%              +10% .. +72% (+failures)  <= 0.32
and |c| < 1e-5 for every RRG method (the half-pixel phases remove aliasing).
``built`` (``--quick --methods exact,built``, PSFs A, E and D, F in two runs;
not yet the full grid): large |m| <= 0.07%, |c| <= 3.1e-4, |alpha| <= 6e-4;
small |m| <= 0.42%, |c| <= 7.7e-4, |alpha| <= 0.0027 -- what is left is the
noise of the 100 stars (S/N 300-3000) and the light beyond the 32-px PSF stamp.
``--control`` (Gaussian PSFs): improved |m| <= 0.3%, |alpha| <= 0.0012: the
chain is right; the WFPC2 PSF is not Gaussian, so the first-order picture of
a Gaussian isotropic part plus a compact anisotropic part is what limits it.
``--camera``: exact |m| <= 0.24%, |c| <= 1e-5; improved adds |c| up to 1.6e-3
for small galaxies at a chip edge.

The benchmark grid and the S/N 20 noise run (issue 11 section 5)
    ``--noise 20 --pairs 10`` measures the same rings again with Gaussian
    pixel noise at a weighted S/N of 20 (``flux / flux_err`` of
    ``measure_moments`` at the galaxy's omega), ``+n`` and ``-n`` per pair:
    the rings cancel the shape noise, the pairs the terms linear in the noise,
    and the noise bias (second order) is ``m(S/N 20) - m(noiseless)`` with the
    scatter of the pairs as its error; the pulls of ``built``'s ``e1_err,
    e2_err`` are printed too.  The grid, one PSF per run (A-D and the untuned
    E, F), and its summary against the goals: ``validation/grid_summary.py``
    (results in ``results/shear_recovery_snr20_grid<PSF>.ecsv`` and
    ``results/shear_recovery_grid.ecsv``).

Size bins use d' = sqrt(d2) of the raw weighted moments (the paper's binning):
small 1.0 < d' < 1.5 px, large d' > 1.5 px.  The default run takes a few
minutes on one core; ``--quick`` uses two PSFs and fewer sizes; ``--control``
replaces the optical PSFs by elliptical Gaussians (the chain's own accuracy).

The scene (the constants, the PSFs A-F, the GalSim drawing and :class:`Setup`)
is in ``recovery_setup.py``, shared with ``noise_bias.py``.
"""

import argparse
import time

import numpy as np
from recovery_setup import (E_INTRINSIC, HALF_PIXEL_PHASES, METHODS, N_ORIENT, NOISE_METHODS, OMEGA_STAR, PAD, PSFS,
                            SHEARS, SIZES, STAMP, Setup, draw_stamp, galaxy_profile, measure_mosaic, omega_rule,
                            stack_tables)
from study_results import write


def run_setup(setup, sizes, rng_offsets, methods, noise=None, noise_options=None):
    """Render and measure every galaxy of one PSF orientation; returns per-galaxy arrays
    (``noise_options``: keywords of :func:`_noise_runs`)."""
    import galsim

    from ksbcore.correct import correct

    rows = []
    stamps, offsets, omegas = [], [], []
    for kind, hlrs in sizes.items():
        for hlr in hlrs:
            omega = omega_rule(setup, kind, hlr)
            for k in range(N_ORIENT):
                base = galaxy_profile(kind, hlr).shear(e=E_INTRINSIC, beta=(np.pi * k / N_ORIENT) * galsim.radians)
                for phase in HALF_PIXEL_PHASES:
                    offset = rng_offsets[(kind, hlr, k)] + phase
                    for s, (g1, g2) in enumerate(SHEARS):
                        stamps.append(draw_stamp(setup.observe(base.shear(g1=g1, g2=g2)), offset))
                        offsets.append(offset)
                        omegas.append(omega)
                        rows.append((kind, hlr, k, s))
    offsets = np.array(offsets)
    omegas = np.array(omegas)
    raw, image = measure_mosaic(stamps, offsets, omegas)
    n = len(raw)
    phi = np.broadcast_to(setup.phi, (n, 2, 2))
    out = {"kind": np.array([r[0] for r in rows]), "hlr": np.array([r[1] for r in rows]),
           "shear": np.array([r[3] for r in rows]), "dprime": np.sqrt(np.asarray(raw["d2"]))}
    for method in methods:
        if method == "KSB":
            continue
        if method == "exact":
            corr = _deconvolved(setup, image, raw, omegas)  # PSF and camera removed together
        elif method == "built":
            from ksbcore import measure_deconvolved

            corr = correct(measure_deconvolved(image, raw["x"], raw["y"], omegas, setup.built_psf()),
                           stages="d", phi=phi)
        elif method == "impr@w":
            psf = stack_tables([setup.psf_at(w, "improved") for w in omegas])
            corr = correct(raw, psf, phi=phi, method="improved")
        else:
            psf = stack_tables([setup.psf_at(OMEGA_STAR, method)] * n)
            corr = correct(raw, psf, phi=phi, method=method)
        out[method] = corr
    if "KSB" in methods:
        g = np.full((n, 2), np.nan)
        for i, stamp in enumerate(stamps):
            img = galsim.ImageD(stamp, scale=1.0)
            res = galsim.hsm.EstimateShear(img, setup.psf_image, shear_est="KSB", strict=False)
            if res.error_message == "" and np.hypot(res.corrected_g1, res.corrected_g2) < 1:
                g[i] = res.corrected_g1, res.corrected_g2
        out["KSB"] = g
    p = setup.psf_at(OMEGA_STAR, "improved")
    out["psf"] = (float(p["p11"][0]), float(p["p12"][0]), float(p["p22"][0]))
    if noise is not None:
        out["noisy"] = _noise_runs(setup, image, raw, omegas, phi, out, [m for m in methods if m in NOISE_METHODS],
                                   *noise, **(noise_options or {}))
    return out


def _noise_runs(setup, image, raw, omegas, phi, clean, methods, snr, pairs, seed, noise_bias=False,
                common_noise=False, renoise=False, copies=None, copy_draws=1):
    """The galaxies with pixel noise at weighted S/N ``snr`` (``flux / flux_err`` of measure_moments
    at their omega), ``pairs`` times ``+n`` and ``-n`` (a pair's mean cancels the terms linear in
    the noise, keeps the noise bias): per method the corrected tables of every realisation
    (realisation-major, a ``pair`` column); the pulls ``(e - e_noiseless) / e_err`` of ``built``.
    ``noise_bias``: ``built`` also measures each galaxy's second-order noise bias
    (``measure_deconvolved(noise_bias=True)``, columns kept through stage d).
    ``common_noise``: the same noise stamp for the galaxy under each of the SHEARS (consecutive
    rows), so that the noise largely cancels in the slope m (its expectation is unchanged).
    ``renoise``: ``built`` also with the re-noising extrapolation (``noise_bias="renoise"``,
    :mod:`ksbcore.renoise`) on the same realisations, as method ``built+rn``; its copies' noise
    is drawn from ``(seed, pair)`` (common to the four shears with ``common_noise``, and to
    ``+n`` and ``-n``).
    ``copies``: the added variances ``k`` (units of the pixel variance) of copies of ``built``'s
    realisations, ``d +- sqrt(k) n'`` with the ``renoise`` copies' ``n'`` (the same draw), each
    measured and flagged as the data (stage d): method ``built+copies``, realisation-major, then
    copy (``k`` in order, then ``copy_draws`` independent draws of ``n'``, the first the renoise
    copies', others from ``(seed, pair, draw)``, ``+`` before ``-``; a ``copy`` column), for the
    sample-level extrapolation of ``noise_bias.py --population``."""
    from astropy.table import vstack
    from ksbcore import measure_deconvolved
    from ksbcore.correct import correct
    from ksbcore.moments import measure_moments
    from ksbcore.noise_bias import NOISE_BIAS_COLUMNS

    n = len(raw)
    cols = int(np.ceil(np.sqrt(n)))
    x_in, y_in = np.asarray(raw["x_input"]), np.asarray(raw["y_input"])
    unit = measure_moments(image, x_in, y_in, omegas, variance=1.0)
    sigma = np.asarray(unit["flux"]) / (snr * np.asarray(unit["flux_err"]))
    grid = np.r_[sigma, np.zeros((-n) % cols)]  # the mosaic's tiles, row by row
    smap = np.zeros(image.shape)
    tiles = np.kron(grid.reshape(-1, cols), np.ones((STAMP, STAMP)))
    smap[PAD:PAD + tiles.shape[0], PAD:PAD + tiles.shape[1]] = tiles
    smap[smap == 0] = sigma.min()  # the empty border and tiles: noise like the faintest neighbour
    variance = smap**2
    rng = np.random.default_rng(seed)
    tables = {m: [] for m in methods}
    if renoise and "built" in methods:
        tables["built+rn"] = []
    if copies and "built" in methods:
        tables["built+copies"] = []
    pulls = []
    psf_star = {m: stack_tables([setup.psf_at(OMEGA_STAR, m)] * n) for m in methods if m in ("paper", "improved")}
    def draw(generator):
        field = generator.standard_normal(image.shape)
        if common_noise:
            tiles = generator.standard_normal((n // len(SHEARS), STAMP, STAMP)).repeat(len(SHEARS), axis=0)
            for k in range(n):
                r0, c0 = PAD + (k // cols) * STAMP, PAD + (k % cols) * STAMP
                field[r0:r0 + STAMP, c0:c0 + STAMP] = tiles[k]
        return field

    for pair in range(pairs):
        noise = draw(rng) * smap
        # the copies' own noise: a separate stream, so the data's realisations are those without --renoise
        unit_copy = draw(np.random.default_rng((seed, pair))) if {"built+rn", "built+copies"} & set(tables) \
            else None
        more_draws = [draw(np.random.default_rng((seed, pair, d))) for d in range(1, copy_draws if copies else 1)]
        for sign in (1.0, -1.0):
            noisy = image + sign * noise
            meas = measure_moments(noisy, x_in, y_in, omegas, variance=variance)
            for method in methods:
                if method == "built":
                    deconv = measure_deconvolved(noisy, meas["x"], meas["y"], omegas, setup.built_psf(),
                                                 variance=variance, noise_bias=noise_bias)
                    ref = clean["built"]
                    pulls.append(np.stack([(deconv["e1"] - ref["e1"]) / deconv["e1_err"],
                                           (deconv["e2"] - ref["e2"]) / deconv["e2_err"]], -1))
                    table = correct(deconv, stages="d", phi=phi)
                    for c in NOISE_BIAS_COLUMNS if noise_bias else ():
                        table[c] = deconv[c]
                    for c, (k, u, pm) in enumerate((k, u, pm) for k in copies or () for u in [unit_copy, *more_draws]
                                                   for pm in (1.0, -1.0)):
                        copy = measure_deconvolved(noisy + pm * np.sqrt(k) * u * smap, meas["x"], meas["y"],
                                                   omegas, setup.built_psf())
                        copy = correct(copy, stages="d", phi=phi)
                        copy["pair"], copy["copy"] = np.full(n, pair), np.full(n, c)
                        tables["built+copies"].append(copy)
                    if "built+rn" in tables:
                        renoised = measure_deconvolved(noisy, meas["x"], meas["y"], omegas, setup.built_psf(),
                                                       variance=variance, noise_bias="renoise", unit_noise=unit_copy)
                        extra = correct(renoised, stages="d", phi=phi)
                        for c in NOISE_BIAS_COLUMNS:
                            extra[c] = renoised[c]
                        extra["pair"] = np.full(n, pair)
                        tables["built+rn"].append(extra)
                else:
                    table = correct(meas, psf_star[method], phi=phi, method=method)
                table["pair"] = np.full(n, pair)
                tables[method].append(table)
    out = {m: vstack(t, metadata_conflicts="silent") for m, t in tables.items()}
    out["pulls"] = np.concatenate(pulls) if pulls else None
    out["sigma"] = sigma
    return out


def _deconvolved(setup, image, raw, omegas):
    """Intrinsic moments at omega_t = sqrt(omega^2 + g^2) (the chain's omega_g)."""
    from ksbcore.deconvolve import deconvolved_moments

    g2 = 0.5 * (float(setup.psf_at(OMEGA_STAR, "improved")["p11"][0])
                + float(setup.psf_at(OMEGA_STAR, "improved")["p22"][0]))
    parts, order = [], []
    for w in np.unique(omegas):
        idx = np.flatnonzero(omegas == w)
        parts.append(deconvolved_moments(image, np.asarray(raw["x"])[idx], np.asarray(raw["y"])[idx],
                                         setup.kernel(np.sqrt(w**2 + g2))))
        order.append(idx)
    table = stack_tables(parts)
    return table[np.argsort(np.concatenate(order))]


def _noisy_view(data, method):
    """A noise run's rows shaped for :func:`_estimate`: its table, shear index and pair."""
    table = data["noisy"][method]
    repeat = len(table) // len(data["shear"])
    return {method: table, "shear": np.tile(data["shear"], repeat), "pair": np.asarray(table["pair"])}


def _estimate(data, method, select, noise_bias="none"):
    """gamma_hat per shear (4, 2) for the selected galaxies, and the rejected count
    (``noise_bias`` of :func:`ksbcore.shear.shear`)."""
    from ksbcore.shear import shear

    est = np.full((len(SHEARS), 2), np.nan)
    rejected = 0
    for s in range(len(SHEARS)):
        sel = select & (data["shear"] == s)
        if method == "KSB":
            g = data["KSB"][sel]
            good = np.all(np.isfinite(g), axis=1)
            est[s] = g[good].mean(axis=0) if good.any() else np.nan
            rejected += int((~good).sum())
        else:
            r = shear(data[method][sel], noise_bias=noise_bias)
            est[s] = r["gamma1"], r["gamma2"]
            rejected += r["n_rejected"]
    return est, rejected


def _fit(est_plus, est_minus, e_psf):
    """m, c (per component) from both orientations, and alpha along e^p."""
    m, c = np.zeros(2), np.zeros((2, 2))
    for k in range(2):
        for o, est in enumerate((est_plus, est_minus)):
            slope, icpt = np.polyfit(SHEARS[:, k], est[:, k], 1)
            m[k] += (slope - 1) / 2
            c[o, k] = icpt
    alpha = float(np.dot(c[0] - c[1], e_psf) / (2 * np.dot(e_psf, e_psf)))
    return m, c.mean(axis=0), alpha


def _worker(task):
    """One PSF orientation, run in a worker process (GalSim objects built there)."""
    label, rotate, sizes, offsets, methods, camera, control, seed, noise, noise_options = task
    _, chip, x, y, focus = PSFS[label]
    setup = Setup(chip, x, y, focus, rotate, camera, np.random.default_rng(seed + 1), control=control)
    t0 = time.time()
    data = run_setup(setup, sizes, offsets, methods,
                     noise=None if noise is None else (*noise, seed + 3 + 2 * list(PSFS).index(label) + rotate),
                     noise_options=noise_options)
    data["seconds"] = time.time() - t0
    return data


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--camera", action="store_true", help="apply and correct the WFPC2 camera distortion")
    ap.add_argument("--quick", action="store_true", help="PSFs A and B, three sizes per profile")
    ap.add_argument("--psfs", default=None, help="comma-separated PSF labels (default all: A,B,C,D)")
    ap.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated, from {METHODS}")
    ap.add_argument("--seed", type=int, default=2000)
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--control", action="store_true",
                    help="replace each optical PSF by an elliptical Gaussian of its size and shape (pixel and "
                         "charge diffusion kept): the chain's own accuracy")
    ap.add_argument("--noise", type=float, default=None, metavar="SNR",
                    help=f"also measure {', '.join(NOISE_METHODS)} with pixel noise at this weighted S/N")
    ap.add_argument("--out-suffix", default="", help="appended to the results file's name")
    ap.add_argument("--pairs", type=int, default=40, help="noise realisations (+n, -n pairs) with --noise")
    ap.add_argument("--noise-bias", action="store_true",
                    help="with --noise: also built with its second-order noise-bias correction (ksbcore.noise_bias), "
                         "rows built+nb@SNR on the same realisations")
    ap.add_argument("--renoise", action="store_true",
                    help="with --noise: also built with the re-noising extrapolation (ksbcore.renoise), rows "
                         "built+rn@SNR on the same realisations")
    ap.add_argument("--common-noise", action="store_true",
                    help="with --noise: one noise stamp per galaxy for all four shears (m's noise cancels)")
    args = ap.parse_args()
    t_start = time.time()
    rng = np.random.default_rng(args.seed)
    labels = args.psfs.split(",") if args.psfs else (["A", "B"] if args.quick else list(PSFS))
    sizes = {k: v[::2] for k, v in SIZES.items()} if args.quick else SIZES
    methods = [m for m in args.methods.split(",") if m]
    offsets = {(kind, hlr, k): rng.uniform(-0.25, 0.25, 2)
               for kind, hlrs in sizes.items() for hlr in hlrs for k in range(N_ORIENT)}

    print(__doc__.split("\n")[0])
    if args.control:
        print("CONTROL RUN: Gaussian PSFs (same size and e as the optical PSFs), pixel and charge diffusion")
    print(f"camera distortion: {'applied and corrected' if args.camera else 'off'}; omega* = {OMEGA_STAR} px; "
          f"|e_int| = {E_INTRINSIC}; {N_ORIENT} orientations; shears {SHEARS.tolist()}")
    header = (f"{'PSF':<3} {'|e_p|':>5} {'g':>5} {'prof':<4} {'bin':<5} {'n':>4} {'<d`>':>5} {'method':<8} "
              f"{'m1':>8} {'m2':>8} {'c1':>9} {'c2':>9} {'alpha':>8} {'rej':>5}")
    summary = {}
    rows = []
    noise = None if args.noise is None else (args.noise, args.pairs)
    noise_options = {"noise_bias": args.noise_bias, "common_noise": args.common_noise, "renoise": args.renoise}
    tasks = [(label, rotate, sizes, offsets, methods, args.camera, args.control, args.seed, noise, noise_options)
             for label in labels for rotate in (False, True)]
    if args.jobs > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            results = list(pool.map(_worker, tasks))
    else:
        results = [_worker(t) for t in tasks]
    for k, label in enumerate(labels):
        name = PSFS[label][0]
        data = results[2 * k:2 * k + 2]
        seconds = sum(d["seconds"] for d in data)
        from ksbcore.psf import psf_size_ellipticity

        g, e1p, e2p = psf_size_ellipticity(*data[0]["psf"])
        e_psf = np.array([float(e1p), float(e2p)])
        print(f"\nPSF {label}: {name}: g = {float(g):.3f} px, e^p = ({e_psf[0]:+.3f}, {e_psf[1]:+.3f}) at omega* = 2 "
              f"[{seconds:.0f} s of work]")
        print(header)
        for kind in sizes:
            for bin_name, lo, hi in (("small", 1.0, 1.5), ("large", 1.5, np.inf)):
                # Bin whole rings (same galaxies in both orientations) on their mean d'.
                d0 = data[0]
                ring_d = {h: d0["dprime"][(d0["kind"] == kind) & (d0["hlr"] == h)].mean() for h in sizes[kind]}
                in_bin = [h for h, dp in ring_d.items() if lo < dp <= hi]
                sel0 = (d0["kind"] == kind) & np.isin(d0["hlr"], in_bin)
                sel = [sel0, sel0]
                n = int(sel0.sum())
                if n == 0:
                    continue
                dmean = float(np.mean(data[0]["dprime"][sel[0]]))
                for method in methods:
                    est = [_estimate(d, method, s) for d, s in zip(data, sel)]
                    n_rej = est[0][1] + est[1][1]
                    m, c, alpha = _fit(est[0][0], est[1][0], e_psf)
                    # alpha = dc/de^p is only measurable for a clearly elliptical PSF
                    summary.setdefault((method, bin_name), []).append(
                        (m, c, alpha if np.hypot(*e_psf) > 0.05 else 0.0))
                    rows.append({"psf": label, "psf_e": float(np.hypot(*e_psf)), "psf_g": float(g), "profile": kind,
                                 "size_bin": bin_name, "n": n, "dprime_mean": dmean, "method": method,
                                 "m1": float(m[0]), "m2": float(m[1]), "c1": float(c[0]), "c2": float(c[1]),
                                 "alpha": float(alpha), "n_rejected": int(n_rej)})
                    print(f"{label:<3} {np.hypot(*e_psf):5.3f} {float(g):5.3f} {kind:<4} {bin_name:<5} {n:4d} "
                          f"{dmean:5.2f} {method:<8} {m[0]:+8.4f} {m[1]:+8.4f} {c[0]:+9.5f} {c[1]:+9.5f} "
                          f"{alpha:+8.4f} {n_rej:5d}")
                    if "noisy" not in data[0] or method not in data[0]["noisy"]:
                        continue
                    # the same rings with noise: every pair of realisations, and their mean
                    noisy = [_noisy_view(d, method) for d in data]
                    pairs = np.unique(noisy[0]["pair"])
                    sel_n = [np.tile(sel0, 2 * pairs.size)] * 2
                    base_row = rows[-1]
                    variants = [("", "none", method)] + ([("+nb", "second_order", method)] if method == "built"
                                                          and args.noise_bias else []) \
                        + ([("+rn", "renoise", "built+rn")] if method == "built" and args.renoise else [])
                    for suffix, nb, key in variants:
                        views = [_noisy_view(d, key) for d in data]
                        est = [_estimate(d, key, s, nb) for d, s in zip(views, sel_n)]
                        mn, cn, an = _fit(est[0][0], est[1][0], e_psf)
                        per_pair = np.array([_fit(*[_estimate(d, key, s & (d["pair"] == k), nb)[0]
                                                    for d, s in zip(views, sel_n)], e_psf)[0] for k in pairs])
                        m_err = per_pair.std(axis=0, ddof=1) / np.sqrt(pairs.size)
                        bias = mn - m
                        n_rej = est[0][1] + est[1][1]
                        summary.setdefault((f"{method}{suffix}@{args.noise:g}", bin_name), []).append(
                            (mn, cn, an if np.hypot(*e_psf) > 0.05 else 0.0, bias, m_err))
                        row = dict(base_row, method=f"{method}{suffix}@{args.noise:g}", m1=float(mn[0]),
                                   m2=float(mn[1]), c1=float(cn[0]), c2=float(cn[1]), alpha=float(an),
                                   n_rejected=int(n_rej), noise_bias1=float(bias[0]), noise_bias2=float(bias[1]),
                                   m1_err=float(m_err[0]), m2_err=float(m_err[1]))
                        if method == "built":
                            pull = np.concatenate([d["noisy"]["pulls"][np.tile(sel0, 2 * pairs.size)] for d in data])
                            pull = pull[np.all(np.isfinite(pull), axis=1)]
                            row.update(pull_rms1=float(np.sqrt(np.mean(pull[:, 0] ** 2))),
                                       pull_rms2=float(np.sqrt(np.mean(pull[:, 1] ** 2))))
                        rows.append(row)
                        print(f"{'':<3} {'':5} {'':5} {'':<4} {'':<5} {n:4d} {'':5} "
                              f"{'@S/N' + suffix:<7}{args.noise:<4g} "
                              f"{mn[0]:+8.4f} {mn[1]:+8.4f} {cn[0]:+9.5f} {cn[1]:+9.5f} {an:+8.4f} {n_rej:5d}  "
                              f"noise bias {bias[0]:+.4f} +- {m_err[0]:.4f}, {bias[1]:+.4f} +- {m_err[1]:.4f}"
                              + (f"  pull rms {row['pull_rms1']:.3f}, {row['pull_rms2']:.3f}" if "pull_rms1" in row
                                 else ""))
    print("\nSummary over PSFs and profiles: worst |m|, |c|, |alpha| per method and size bin "
          "(alpha over PSFs with |e^p| > 0.05)")
    for (method, bin_name), vals in sorted(summary.items()):
        m = max(np.abs(v[0]).max() for v in vals)
        c = max(np.abs(v[1]).max() for v in vals)
        a = max(abs(v[2]) for v in vals)
        mean_m = np.mean([v[0].mean() for v in vals])
        print(f"  {method:<8} {bin_name:<5}  mean m {mean_m:+.4f}  max|m| {m:.4f}  max|c| {c:.5f}  max|alpha| {a:.4f}"
              + (f"  max|noise bias| {max(np.abs(v[3]).max() for v in vals):.4f} (+- "
                 f"{max(v[4].max() for v in vals):.4f})" if len(vals[0]) > 3 else ""))
    print(f"\ntotal time {time.time() - t_start:.0f} s")
    for row in rows:  # one set of columns for every row (NaN where a column does not apply)
        for key in ("noise_bias1", "noise_bias2", "m1_err", "m2_err", "pull_rms1", "pull_rms2"):
            row.setdefault(key, np.nan)
    write("shear_recovery" + ("_control" if args.control else "") + ("_camera" if args.camera else "")
          + (f"_snr{args.noise:g}" if args.noise else "") + (f"_{args.out_suffix}" if args.out_suffix else ""), rows,
          quick=bool(args.quick),
          **({"renoise_seed": "built+rn copies: numpy.random.default_rng((noise seed, pair)), noise seed = --seed "
                              "+ 3 + 2 * PSF index + (1 if rotated)"} if args.renoise else {}),
          description="m, c per PSF, profile, size bin and method: gamma_hat = (1 + m) gamma + c")


if __name__ == "__main__":
    main()
