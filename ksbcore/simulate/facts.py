"""Facts of a simulated data set, measured on its files, and its README.

:func:`measure_facts` gives the numbers the sample data's README reports (the
stars the pipeline keeps and their raw moments, the model grids, the galaxy
counts); :func:`write_readme` writes that README (part of
:func:`ksbcore.simulate.make_sample_data`).
"""

from pathlib import Path

import numpy as np
from astropy.table import vstack

from .. import flags as F
from ..io import load_dataset, read_catalogue
from ..moments import measure_moments
from ..outputs import write_text
from ..params import Params
from ..pointing import measure_pointing
from ..psf import psf_moments
from ..selection import select_stars
from ..shapes import rotate_ellipticity
from .fields import DEFAULT_SEED, STAR_FIELDS, STRIP_DETECTOR, STRIP_STATE

__all__ = ["measure_facts", "write_readme"]


def measure_facts(directory, omega_star=2.0):
    """The numbers the README reports, measured on a written data set.

    Star fields: per field the raw star moments at ``omega_star`` of the
    stars the pipeline's selection keeps (:func:`ksbcore.selection.select_stars`),
    mean ``e1r, e2r, e1, e2``, the median PSF radius ``g`` (eq:pij_decomp,
    with the paper's eq:pij_correction; ``g_improved`` with the exact
    Gaussian inversion of :func:`ksbcore.psf.psf_moments`) and the kept
    stars per chip.  Model grids: the
    same means.  Galaxies: catalogue counts per chip and the fractions of
    small (1.0 < d' < 1.5) and large (d' > 1.5) galaxies with |e| < 1 and
    good moments, measured with omega = max(2, sqrt(A/pi)).

    Returns
    -------
    dict
    """
    ds = load_dataset(directory)
    params = Params()
    facts = {"stars": {}, "model_psf": {}, "galaxies": {}}

    def moments(spec):
        images, cat = spec.read_images(), spec.read_catalogue()
        pieces = []
        for chip, im in images.items():
            sel = np.asarray(cat["chip"]) == chip
            sub = cat[sel]
            noise = 1.4826 * np.median(np.abs(im.data[::2, ::2] - np.median(im.data[::2, ::2])))
            var = noise ** 2 if noise > 0 else None
            m = measure_moments(im.data, sub["x"], sub["y"], omega_star, variance=var)
            m["chip"] = np.full(len(m), chip)
            pieces.append((m, sub))
        return images, pieces

    def summary(m):
        e1r, e2r = rotate_ellipticity(m["e1"], m["e2"], m["x"], m["y"])
        out = {k: float(np.mean(v)) for k, v in (("e1r", e1r), ("e2r", e2r), ("e1", m["e1"]), ("e2", m["e2"]))}
        # medians: the series inversion of faint stars has a noisy tail
        out["g"] = float(np.nanmedian(psf_moments(m, omega_star, method="paper")["g"]))
        out["g_improved"] = float(np.nanmedian(psf_moments(m, omega_star, method="improved")["g"]))
        out["n"] = len(m)
        return out

    for spec in ds.of_kind("stars"):
        images, pieces = moments(spec)
        kept, per_chip = [], {}
        for m, sub in pieces:
            if "flux_err" not in m.colnames:
                m["flux_err"] = np.zeros(len(m))
            flags, _ = select_stars(m, sub, images, params, spec.meta)
            good = m[flags == 0]
            per_chip[int(m["chip"][0])] = len(good)
            kept.append(good)
        facts["stars"][spec.name] = {**summary(vstack(kept)), "per_chip": per_chip,
                                     "catalogued": int(sum(len(s) for _, s in pieces)),
                                     "e1r_true": _true_e1r(Path(directory), spec.name)}
    for spec in ds.of_kind("model_psf"):
        _, pieces = moments(spec)
        m = vstack([m[(np.asarray(m["flags"]) & F.BAD_MOMENTS) == 0] for m, _ in pieces])
        facts["model_psf"][spec.name] = summary(m)
    counts, small, large, total = {}, 0, 0, 0
    for spec in ds.of_kind("galaxies"):
        images, cat = spec.read_images(), spec.read_catalogue()
        for chip in images:
            counts[(spec.meta.get("pointing", spec.name), chip)] = int(np.sum(np.asarray(cat["chip"]) == chip))
        if len(cat) == 0:
            continue
        m = measure_pointing(images, cat, params)
        d = np.asarray(m["dprime"])
        ok = ((np.asarray(m["flags"]) & F.BAD_MOMENTS) == 0) & (np.hypot(m["e1"], m["e2"]) < 1)
        small += int(np.sum(ok & (d > 1.0) & (d < 1.5)))
        large += int(np.sum(ok & (d > 1.5)))
        total += len(m)
    facts["galaxies"] = {"n": total, "per_chip_mean": float(np.mean(list(counts.values()))) if counts else 0.0,
                         "per_chip_min": min(counts.values(), default=0),
                         "per_chip_max": max(counts.values(), default=0),
                         "small_fraction": small / total if total else float("nan"),
                         "large_fraction": large / total if total else float("nan")}
    return facts


def _true_e1r(directory, field):
    """Mean rotated ellipticity of a field's true PSF (``truth/psf_truth.ecsv``:
    noiseless, averaged over sub-pixel phases, on a uniform grid), or NaN."""
    path = directory / "truth/psf_truth.ecsv"
    if not path.is_file():
        return float("nan")
    truth = read_catalogue(path, required=("field", "x", "y", "e1", "e2"))
    rows = truth[np.asarray(truth["field"]) == field]
    if len(rows) == 0:
        return float("nan")
    return float(np.mean(rotate_ellipticity(rows["e1"], rows["e2"], rows["x"], rows["y"])[0]))


def write_readme(out, seed, n_pointings, config, facts):
    star_lines = []
    for name, f in facts["stars"].items():
        per_chip = ", ".join(f"WF{c}: {n}" for c, n in sorted(f["per_chip"].items()))
        star_lines.append(f"| {name} | {f['catalogued']} | {per_chip} | {f['e1r']:+.4f} | "
                          f"{f.get('e1r_true', float('nan')):+.4f} | {f['e2r']:+.4f} | "
                          f"{f['e1']:+.4f} | {f['e2']:+.4f} | {f['g']:.3f} | {f['g_improved']:.3f} |")
    model_lines = [f"| {name} | {f['n']} | {f['e1r']:+.4f} | {f['e2r']:+.4f} | {f['e1']:+.4f} | {f['e2']:+.4f} | "
                   f"{f['g']:.3f} | {f['g_improved']:.3f} |" for name, f in facts["model_psf"].items()]
    g = facts["galaxies"]
    states = "\n".join(f"- {name}: {state!r}; {det.exptime_s:.0f} s, sky {det.sky_dn:.1f} DN"
                       for name, (state, det) in STAR_FIELDS.items())
    text = README_TEMPLATE.format(
        seed=seed, n_pointings=n_pointings, command=_command(seed, n_pointings),
        star_rows="\n".join(star_lines), model_rows="\n".join(model_lines),
        n_gal=g["n"], per_chip=g["per_chip_mean"], per_chip_min=g["per_chip_min"], per_chip_max=g["per_chip_max"],
        small=100 * g["small_fraction"], large=100 * g["large_fraction"],
        star_states=states, strip_state=repr(STRIP_STATE), config=config,
        exptime=STRIP_DETECTOR.exptime_s, sky=STRIP_DETECTOR.sky_dn, sky_sigma=STRIP_DETECTOR.sky_sigma_dn)
    write_text(out / "README.md", text)


def _command(seed, n_pointings):
    args = []
    if seed != DEFAULT_SEED:
        args.append(f"--seed {seed}")
    if n_pointings != 6:
        args.append(f"--pointings {n_pointings}")
    return " ".join(["ksbcore simulate", *args])


README_TEMPLATE = """\
# Simulated WFPC2 sample data (NOT archival HST data)

Everything in this directory was **simulated** by `ksbcore.simulate` with
GalSim from published facts about the HST WFPC2 camera (Tiny Tim's optical
model of the WF chips, the Trauger/Holtzman camera-distortion polynomials,
the WFPC2 detector: gain 7 e-/DN, read noise 5 e-, 12-bit ADC, charge
diffusion).  No pixel comes from an HST observation.  It stands in for the
data of Rhodes, Refregier & Groth (2000): the Tiny Tim PSF grids, the M4 and
NGC 6572 star fields and the Survey Strip, so that `ksbcore run` and the
dashboard work out of the box and their results can be checked against a
known truth.

## How it was made

    {command}

(the seed {seed} and {n_pointings} pointings are the defaults; the CLI calls
`ksbcore.simulate.make_sample_data(out_dir, seed={seed}, n_pointings={n_pointings})`).
The same command with `--overwrite` rewrites byte-identical files (without
it the shipped data are never replaced).  `ksbcore simulate
--pointings 28 --out DIR` makes the full 28-pointing strip (8 minutes on 2
cores, 78 MB, 9459 catalogued galaxies; `benchmarks/simulate_strip.py`
times it); its first six pointings are byte-identical to these.

The model, in the order light meets it (section "Overview of the Method" of
the paper): galaxy (exponential disk + de Vaucouleurs bulge) -> lensing
shear -> PSF (GalSim `OpticalPSF`: HST pupil, Tiny Tim's Zernike
coefficients of each chip and their field dependence, focus, 800 nm) ->
camera distortion (`ksbcore.wfpc2`, "trauger" solution at 800 nm, applied to
positions and shapes) -> 0.0996" pixels -> charge diffusion -> Poisson and
read noise, clipping at the ADC saturation.  Images are in DN with the known
sky level subtracted; each field's exposure, sky, gain, read noise and
saturation level (in those units) are in `dataset.toml`.  Details:
`ksbcore/simulate/optics.py`, `render.py`, `fields.py`.

PSF states (the real PSF differs from the model and changes within days):

- model grids: the Tiny Tim model alone, focus -1.5, +2.0, -5.0 um
{star_states}
- Survey Strip: {strip_state} (the same for every pointing)

`radial_astig_waves` is a third-order astigmatism about the chip centre
(waves RMS at 547 nm at 400 px) that the model grid lacks.  The cluster
values (fitted with `python -m ksbcore.simulate.tune_psf_states`) make both clusters'
true PSFs more tangential than the model grid's, as the paper finds: by
0.006 (M4) and 0.016 (NGC 6572) in <e1r>, where the paper's clusters lie
0.005 and 0.018 beyond Tiny Tim's -0.035.  This simulation's model grid is
itself 0.007 more tangential than the paper's Tiny Tim grid (-0.042), so
the clusters' absolute values are too: the true <e1r> below is -0.048
(M4) and -0.058 (NGC 6572) against the paper's -0.040 and -0.053, and the
measured star samples scatter about those (below).

Survey Strip: F814W, {exptime:.0f} s, sky {sky:.1f} DN ({sky_sigma:.2f} DN rms per pixel),
galaxies to I = 27.5 with number counts d log N / dm = 0.33, catalogued by
`sep` (1.5 sigma on the 3x3-filtered image, 5 pixels, deblended) down to a
Kron magnitude I < 26.  Catalogue positions are 0-based pixels (x = column),
`area` is sep's detection area in pixels^2 (the A of omega = max(2, sqrt(A/pi))).

The WF pixel (0.0996") undersamples the PSF, so a star's measured
ellipticity depends on where it falls within its pixel: by up to ~0.1 in e1
between a star on a pixel centre and one on a pixel edge.  Stars at random
positions average over this; the model-PSF grids put their stamps at evenly
spread sub-pixel phases for the same reason, and `truth/psf_truth.ecsv`
averages over 9 phases.

## Files

| path | what |
|---|---|
| `dataset.toml` | the manifest (`ksbcore.io.load_dataset`) |
| `model_psf/model_*.fits, .ecsv` | noiseless model-PSF stamps, 12 x 12 per chip (fig:tt role) |
| `stars/m4.*`, `stars/ngc6572.*` | star fields: all catalogued stars, including saturated, faint and close pairs |
| `strip/pNN.*` | Survey-Strip pointings: images and sep catalogues |
| `truth/shear_truth.ecsv` | **the input shear** of each pointing and chip (`gamma1_true, gamma2_true`) |
| `truth/galaxies.ecsv` | every input galaxy: true and observed position, magnitude, profile, intrinsic e (a distortion), shear, `det_id` of its detection (-1: not detected), `in_catalogue` |
| `truth/stars.ecsv` | every input star: position, magnitude, `peak_dn`, `saturated`, `nearest_px`, `companion_of` |
| `truth/psf_truth.ecsv` | the true PSF of M4, NGC6572 and the strip on a 10 x 10 grid per chip: noiseless star moments at omega* = 2 averaged over 3 x 3 sub-pixel positions (`e1, e2, d2`), and `p11, p12, p22, g` (eq:pij_correction) |

Images are Rice tile-compressed FITS (`ksbcore.io.write_chip_images`,
quantisation step 1/64 of the pixel noise, subtractive dithering); the
compression changes measured ellipticities by far less than 1e-4 on average
(`tests/test_simulate.py::test_compression_does_not_bias_moments`: mean
change -5e-6 +- 5e-6 over 400 noisy galaxies).  The noiseless model-PSF
images cannot be quantised (no noise) and are stored losslessly.

## Measured facts (computed on these files when they were written)

Star fields, stars kept by `ksbcore.selection.select_stars` (default
parameters), raw moments at omega* = 2 px (rotated e about the chip centre;
g: median PSF radius of eq:pij_decomp with the paper's eq:pij_correction,
and with the exact Gaussian inversion of `ksbcore.psf.psf_moments`):

| field | catalogued | kept per chip | <e1r> | true <e1r> | <e2r> | <e1> | <e2> | g (px) | g improved (px) |
|---|---|---|---|---|---|---|---|---|---|
{star_rows}

"true <e1r>" is the mean over the noiseless PSF of `truth/psf_truth.ecsv` (a
uniform grid, averaged over sub-pixel phases); the mean of ~480 stars at
random positions scatters about it by its standard error, about 0.004
(positions and pixel phases more than noise: the M4 stars rendered without
noise give the same mean as measured).

Model-PSF grids, all stamps:

| grid | n | <e1r> | <e2r> | <e1> | <e2> | g (px) | g improved (px) |
|---|---|---|---|---|---|---|---|
{model_rows}

Paper (tab:stats, section "Globular Clusters"): <e1r> of M4 -0.040, NGC 6572
-0.053, Tiny Tim -1.5 um -0.035, +2.0 um -0.033, -5.0 um -0.038; g ~ 0.89 px.

Galaxies: {n_gal} catalogued (I < 26), {per_chip:.1f} per chip on average
({per_chip_min}-{per_chip_max}); with omega = max(2, sqrt(A/pi)), good moments and
|e| < 1: {small:.0f}% small (1.0 < d' < 1.5 px), {large:.0f}% large (d' > 1.5 px)
(paper: 41% and 51%).

Configuration: `{config}`
"""
