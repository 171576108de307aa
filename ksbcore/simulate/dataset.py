"""Assemble the simulated WFPC2 data set: :func:`make_sample_data`.

Layout of the written directory (``dataset.toml`` is the manifest read by
:func:`ksbcore.io.load_dataset`)::

    dataset.toml                 simulated = true, fields, truth
    README.md                    how it was made, what is true, measured facts
    model_psf/model_m1.5.fits    model-PSF grids (kind "model_psf"), + .ecsv
    model_psf/model_p2.0.fits
    model_psf/model_m5.0.fits
    stars/m4.fits, m4.ecsv       star fields (kind "stars")
    stars/ngc6572.fits, .ecsv
    strip/p01.fits, p01.ecsv     Survey-Strip pointings (kind "galaxies")
    ...
    truth/shear_truth.ecsv       pointing, chip, gamma1_true, gamma2_true
    truth/galaxies.ecsv          every input galaxy, matched to the catalogue
    truth/stars.ecsv             every input star, with why it is (not) usable
    truth/psf_truth.ecsv         the true PSF of each field on a grid

Images are multi-extension FITS, one ``SCI`` HDU per chip with ``DETECTOR``,
Rice tile-compressed by :func:`ksbcore.io.write_chip_images` (quantisation
noise 1/64 of the pixel noise, dithered, deterministic seeds).
"""

import contextlib
import functools
import gzip
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

import numpy as np
from astropy.table import Table, vstack

from ..errors import DataError, OutputError
from ..io import load_dataset, write_chip_images, write_manifest, write_table
from ..moments import measure_moments
from ..outputs import ResultSet
from ..psf import psf_moments
from ..tensors import QUAD_SUFFIXES, QUARTIC_SUFFIXES
from .fields import (DEFAULT_SEED, MODEL_FOCUS_UM, STAR_FIELDS, STRIP_DETECTOR, STRIP_STATE, SimConfig,
                     _rng, _KIND_GALAXIES, _KIND_SHEAR, _KIND_STARS, galaxy_chip, model_grid_chip,
                     phased_grid, star_field_chip)
from .facts import measure_facts, write_readme
from .render import PSFGrid, render_chip

__all__ = ["make_sample_data", "default_output_dir", "shear_truth", "measure_facts"]

#: Most pointings one call simulates (the Survey Strip has 28; more is a typo, not a plan).
MAX_POINTINGS = 1000
#: Grids of PSF nodes, filled in the parent before the render workers fork.
_GRIDS = {}


def default_output_dir():
    """``<repository>/sample_data``, where the shipped sample data live."""
    return Path(__file__).resolve().parents[2] / "sample_data"


def _focus_tag(focus):
    return ("m" if focus < 0 else "p") + f"{abs(focus):.1f}"


def shear_truth(seed, n_pointings, chips=(2, 3, 4), rms=0.02):
    """The input shear of every pointing and chip: each component drawn from
    N(0, rms^2) with its own seed (``spawn_key = (3, pointing, chip)``), so a
    pointing's shear does not depend on how many pointings are made."""
    rows = []
    for p in range(1, n_pointings + 1):
        for chip in chips:
            g1, g2 = _rng(seed, _KIND_SHEAR, p, chip).normal(0.0, rms, 2)
            rows.append((f"{p:02d}", chip, float(g1), float(g2)))
    return Table(rows=rows, names=("pointing", "chip", "gamma1_true", "gamma2_true"),
                 dtype=(str, int, float, float))


# --- tasks (run in worker processes) -------------------------------------------

def _task_grid(key, chip, state, config):
    grid = PSFGrid(chip, state.with_fast(config.fast_optics), nodes=config.psf_nodes,
                   distortion=config.distortion)
    return ("grid", key, chip), (grid.positions, grid.images)


def _task_model(focus, chip, config):
    return ("model", focus, chip), model_grid_chip(chip, focus, config)


def _grid(key, chip):
    positions, images = _GRIDS[(key, chip)]
    state = STRIP_STATE if key == "strip" else STAR_FIELDS[key][0]
    return PSFGrid(chip, state, positions, images, distortion=_GRIDS["distortion"])


def _task_stars(name, index, chip, seed, config):
    state, detector = STAR_FIELDS[name]
    rng = _rng(seed, _KIND_STARS, index, chip)
    return ("stars", name, chip), star_field_chip(chip, state, detector, rng, config, psf=_grid(name, chip))


def _task_galaxies(pointing, chip, gamma, seed, config):
    rng = _rng(seed, _KIND_GALAXIES, int(pointing), chip)
    return ("galaxies", pointing, chip), galaxy_chip(chip, pointing, gamma, rng, config,
                                                     psf=_grid("strip", chip))


def _task_psf_truth(key, chip, config):
    """The true PSF of a field on a grid (``config.psf_truth_grid``):
    noiseless stars (with distortion, pixel, diffusion) measured at
    omega* = 2, their moments averaged over ``psf_truth_phases`` squared
    sub-pixel positions, since a single undersampled star's moments depend on
    where it falls in its pixel."""
    grid = _grid(key, chip)
    names = ["j" + s for s in (*QUAD_SUFFIXES, *QUARTIC_SUFFIXES)] + ["x", "y"]
    phases, n_grid = int(config.psf_truth_phases), int(config.psf_truth_grid)
    offsets = (np.arange(phases) + 0.5) / phases - 0.5
    total = None
    for px in offsets:
        for py in offsets:
            xt, yt, xo, yo = phased_grid(chip, n_grid, config.shape, config.distortion, phase=(px, py))
            sources = [{"x_true": x, "y_true": y, "flux": 1.0e5, "profile": None, "stamp": 33}
                       for x, y in zip(xt, yt)]
            image, x_obs, y_obs = render_chip(chip, grid, sources, config.shape, config.distortion)
            m = measure_moments(image, x_obs, y_obs, 2.0)
            values = np.stack([np.asarray(m[n], float) for n in names])
            total = values if total is None else total + values
    mean = Table(dict(zip(names, total / phases ** 2)))
    mean["flags"] = np.zeros(len(mean), np.int64)
    j11, j12, j22 = (np.asarray(mean[n]) for n in ("j11", "j12", "j22"))
    p = psf_moments(mean, 2.0, method="paper")
    table = Table({"field": np.full(len(mean), key), "chip": np.full(len(mean), chip),
                   "x": np.asarray(mean["x"]), "y": np.asarray(mean["y"]),
                   "e1": (j11 - j22) / (j11 + j22), "e2": 2 * j12 / (j11 + j22), "d2": (j11 + j22) / 2,
                   "p11": np.asarray(p["p11"]), "p12": np.asarray(p["p12"]), "p22": np.asarray(p["p22"]),
                   "g": np.asarray(p["g"])})
    return ("psf_truth", key, chip), table


# --- running tasks -------------------------------------------------------------

class _Progress:
    """tqdm when installed, else a plain line per finished task."""

    def __init__(self, total, enabled):
        self.enabled, self.total, self.done, self.start = enabled, total, 0, time.time()
        self.bar = None
        if enabled:
            try:
                from tqdm import tqdm  # deferred: optional, for the progress bar only

                self.bar = tqdm(total=total, desc="simulating WFPC2 chips", unit="task")
            except ImportError:
                pass

    def update(self, label):
        self.done += 1
        if self.bar is not None:
            self.bar.set_postfix_str(label)
            self.bar.update(1)
        elif self.enabled:
            print(f"[{self.done}/{self.total}] {label} ({time.time() - self.start:.0f} s)", file=sys.stderr)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _run(tasks, workers, progress):
    """Run ``(function, args)`` tasks; results keyed by the task's own key."""
    results = {}
    if workers <= 1:
        for fn, args in tasks:
            key, value = fn(*args)
            results[key] = value
            progress.update("/".join(map(str, key)))
        return results
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("fork")) as pool:
        futures = [pool.submit(fn, *args) for fn, args in tasks]
        for future in as_completed(futures):
            key, value = future.result()
            results[key] = value
            progress.update("/".join(map(str, key)))
    return results


# --- the data set -------------------------------------------------------------

def make_sample_data(out_dir, seed=DEFAULT_SEED, n_pointings=6, progress=True, workers=None,
                     config=SimConfig(), overwrite=False):
    """Simulate the WFPC2 data set and write it in the manifest format.

    Parameters
    ----------
    out_dir : str or Path
        Output directory.  Written as one :class:`ksbcore.outputs.ResultSet`
        (checked and locked before any work, renamed into place when
        complete).  An existing non-empty directory is refused unless
        ``overwrite`` and it is a simulated data set (its ``dataset.toml``
        says ``simulated = true``); nothing else is ever replaced.  The
        shipped data are :func:`default_output_dir`.
    seed : int
        Master seed (default :data:`~.fields.DEFAULT_SEED`, the shipped data).
    n_pointings : int
        Survey-Strip pointings (default 6, as shipped; 28 is the full strip).
    progress : bool
        Show progress (tqdm if installed, else one line per task on stderr).
    workers : int, optional
        Processes (default: the number of CPUs, at most 8).  1 runs everything
        in this process.
    config : SimConfig
        Population, detector and grid knobs.
    overwrite : bool
        Replace an existing simulated data set at ``out_dir``.

    Returns
    -------
    Path
        The output directory.

    Notes
    -----
    The same seed and arguments give byte-identical files.  The shipped
    data (6 pointings) take about 4.5 minutes on 2 cores, the full strip
    (28 pointings) 8 minutes (``benchmarks/simulate_strip.py``).
    """
    seed, n_pointings = _check_arguments(seed, n_pointings, workers)
    if out_dir is None:
        raise OutputError("make_sample_data: give the output directory (the shipped data are "
                          "default_output_dir(); replacing them needs overwrite=True)")
    with ResultSet(out_dir, kind="ksbcore simulate", overwrite=overwrite, recognise=_is_simulated_dataset,
                   record=False) as result_set:
        return _make(result_set, seed, n_pointings, progress, workers, config)


def _check_arguments(seed, n_pointings, workers):
    """Validate before any work; one-line DataError otherwise."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**63:
        raise DataError(f"seed={seed!r}: must be an integer in [0, 2**63)")
    if (isinstance(n_pointings, bool) or not isinstance(n_pointings, (int, np.integer))
            or not 1 <= n_pointings <= MAX_POINTINGS):
        raise DataError(f"pointings={n_pointings!r}: must be an integer from 1 to {MAX_POINTINGS}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, (int, np.integer))
                                or workers < 1):
        raise DataError(f"workers={workers!r}: must be a positive integer")
    return int(seed), int(n_pointings)


def _is_simulated_dataset(directory):
    """True for a directory holding a data set this simulator wrote (replaceable)."""
    try:
        return load_dataset(directory).simulated
    except DataError:
        return False


def _make(result_set, seed, n_pointings, progress, workers, config):
    out = result_set.directory
    workers = int(workers or min(os.cpu_count() or 1, 8))
    chips = tuple(config.chips)
    shear = shear_truth(seed, n_pointings, chips, config.shear_rms)
    pointings = [f"{p:02d}" for p in range(1, n_pointings + 1)]
    grid_keys = [*STAR_FIELDS, "strip"]
    stage1 = ([(_task_grid, (k, c, STRIP_STATE if k == "strip" else STAR_FIELDS[k][0], config))
               for k in grid_keys for c in chips]
              + [(_task_model, (f, c, config)) for f in MODEL_FOCUS_UM for c in chips])
    n_stage2 = len(chips) * (len(STAR_FIELDS) + n_pointings + len(grid_keys))
    bar = _Progress(len(stage1) + n_stage2, progress)
    t0 = time.time()
    try:
        results = _run(stage1, workers, bar)
        _GRIDS.clear()
        _GRIDS.update({(k, c): results.pop(("grid", k, c)) for k in grid_keys for c in chips})
        _GRIDS["distortion"] = config.distortion
        gamma = {(str(r["pointing"]), int(r["chip"])): (float(r["gamma1_true"]), float(r["gamma2_true"]))
                 for r in shear}
        stage2 = ([(_task_stars, (name, i + 1, c, seed, config)) for i, name in enumerate(STAR_FIELDS)
                   for c in chips]
                  + [(_task_galaxies, (p, c, gamma[(p, c)], seed, config)) for p in pointings for c in chips]
                  + [(_task_psf_truth, (k, c, config)) for k in grid_keys for c in chips])
        results.update(_run(stage2, workers, bar))
    finally:
        _GRIDS.clear()
        bar.close()
    elapsed = time.time() - t0
    with _deterministic_gzip():
        _write(out, results, shear, pointings, chips, seed, config)
    facts = measure_facts(out)
    write_readme(out, seed, n_pointings, config, facts)
    if progress:
        print(f"simulated {n_pointings} pointings in {elapsed:.0f} s with {workers} process(es)", file=sys.stderr)
    return result_set.out


@contextlib.contextmanager
def _deterministic_gzip():
    """Make FITS tile compression reproducible.

    Tiles that cannot be quantised (noise estimate 0: the empty rows of the
    noiseless model-PSF images) are stored losslessly with GZIP, and
    astropy's GZIP codec (``astropy.io.fits.hdu.compressed._codecs``) writes
    the current time into each gzip header, so the same data would give
    different bytes.  Within this context the codec writes ``mtime = 0``.
    A private astropy name: if it is ever missing, nothing is patched (and
    the determinism test says so).
    """
    try:
        from astropy.io.fits.hdu.compressed import _codecs
    except ImportError:  # pragma: no cover - other astropy layouts
        yield
        return
    original = getattr(_codecs, "gzip_compress", None)
    if original is None:  # pragma: no cover
        yield
        return
    _codecs.gzip_compress = functools.partial(gzip.compress, mtime=0)
    try:
        yield
    finally:
        _codecs.gzip_compress = original


def _header(kind, name, seed, **cards):
    header = {"SIMULATE": (True, "simulated by ksbcore.simulate, not HST data"),
              "ORIGIN": "ksbcore.simulate (GalSim)", "INSTRUME": "WFPC2", "FILTNAM1": "F814W",
              "FIELD": name, "DATAKIND": kind, "SIMSEED": int(seed)}
    header.update(cards)
    return header


def _write(out, results, shear, pointings, chips, seed, config):
    out.mkdir(parents=True, exist_ok=True)
    fields = []
    # model-PSF grids
    for focus in MODEL_FOCUS_UM:
        tag = _focus_tag(focus)
        images = {c: results[("model", focus, c)][0] for c in chips}
        cat = vstack([results[("model", focus, c)][1] for c in chips])
        image, catalogue = f"model_psf/model_{tag}.fits", f"model_psf/model_{tag}.ecsv"
        write_chip_images(out / image, images, _header("model_psf", f"model {focus:+.1f}um", seed,
                                                       FOCUS=focus), compress=True)
        write_table(_rounded(cat), out / catalogue)
        fields.append({"name": f"model{focus:+.1f}um", "kind": "model_psf", "image": image,
                       "catalogue": catalogue, "focus_um": focus, "noiseless": True,
                       "description": "Tiny-Tim-like model PSF grid (GalSim), camera distortion applied"})
    # star fields
    star_truth = []
    for name, (state, detector) in STAR_FIELDS.items():
        images = {c: results[("stars", name, c)][0] for c in chips}
        cat = vstack([results[("stars", name, c)][1] for c in chips])
        truth = vstack([results[("stars", name, c)][2] for c in chips])
        truth.add_column(np.full(len(truth), name), name="field", index=0)
        star_truth.append(truth)
        stem = name.lower()
        image, catalogue = f"stars/{stem}.fits", f"stars/{stem}.ecsv"
        write_chip_images(out / image, images, _header("stars", name, seed, FOCUS=state.focus_um,
                                                       EXPTIME=detector.exptime_s,
                                                       ATODGAIN=detector.gain), compress=True)
        write_table(_rounded(cat), out / catalogue)
        fields.append({"name": name, "kind": "stars", "image": image, "catalogue": catalogue,
                       **_plain(state.as_dict()), **detector.as_dict()})
    # galaxy pointings
    galaxy_truth = []
    for p in pointings:
        images = {c: results[("galaxies", p, c)][0] for c in chips}
        cat = vstack([results[("galaxies", p, c)][1] for c in chips])
        truth = vstack([results[("galaxies", p, c)][2] for c in chips])
        truth.add_column(np.full(len(truth), p), name="pointing", index=0)
        galaxy_truth.append(truth)
        image, catalogue = f"strip/p{p}.fits", f"strip/p{p}.ecsv"
        write_chip_images(out / image, images, _header("galaxies", f"p{p}", seed, FOCUS=STRIP_STATE.focus_um,
                                                       EXPTIME=STRIP_DETECTOR.exptime_s,
                                                       ATODGAIN=STRIP_DETECTOR.gain), compress=True)
        write_table(_rounded(cat), out / catalogue)
        fields.append({"name": f"p{p}", "kind": "galaxies", "pointing": p, "image": image,
                       "catalogue": catalogue, **_plain(STRIP_STATE.as_dict()), **STRIP_DETECTOR.as_dict(),
                       "detection": f"sep, {config.detect_thresh} sigma, minarea {config.detect_minarea}",
                       "mag_limit": config.catalogue_mag_limit})
    write_table(_rounded(shear), out / "truth/shear_truth.ecsv")
    write_table(_rounded(vstack(galaxy_truth)), out / "truth/galaxies.ecsv")
    write_table(_rounded(vstack(star_truth)), out / "truth/stars.ecsv")
    psf_truth = vstack([results[("psf_truth", k, c)] for k in [*STAR_FIELDS, "strip"] for c in chips])
    write_table(_rounded(psf_truth), out / "truth/psf_truth.ecsv")
    manifest = {"name": "Simulated WFPC2 (F814W): model PSF grids, M4 and NGC 6572 star fields, "
                        f"{len(pointings)} Survey-Strip pointings",
                "simulated": True,
                "description": "Simulated with GalSim by ksbcore.simulate from published WFPC2 facts "
                               "(Tiny Tim optics, camera distortion, detector); NOT archival HST data. "
                               "Input shears in truth/shear_truth.ecsv; see README.md.",
                "seed": int(seed), "truth": "truth/shear_truth.ecsv", "fields": fields}
    write_manifest(out, manifest)


#: Decimals kept in written tables, by column: positions to 1e-4 px, the
#: rest to what the truth needs (the files stay small; nothing measurable is lost).
_DECIMALS = {"x": 4, "y": 4, "x_true": 4, "y_true": 4, "mag": 4, "flux_e": 2, "flux_dn": 3, "peak_dn": 3,
             "nearest_px": 3, "disk_hlr_px": 4, "bulge_hlr_px": 4, "bulge_fraction": 4, "e1_int": 6,
             "e2_int": 6, "gamma1": 7, "gamma2": 7, "det_separation_px": 4, "e1": 6, "e2": 6, "d2": 6,
             "p11": 6, "p12": 6, "p22": 6, "g": 6, "gamma1_true": 7, "gamma2_true": 7}


def _rounded(table):
    """A copy of ``table`` with float columns rounded per :data:`_DECIMALS`."""
    table = table.copy()
    for name in table.colnames:
        if name in _DECIMALS and table[name].dtype.kind == "f":
            table[name] = np.round(np.asarray(table[name], float), _DECIMALS[name])
    return table


def _plain(d):
    return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in d.items()}
