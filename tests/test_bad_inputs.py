"""A table of bad inputs (API, CLI, manifest, truncated FITS, wrong types,
empty, huge values) and the outcome each must have.

Outcomes
    ``error``   a one-line ksbcore error (API: a KsbcoreError; CLI: exit 2 and
                one line on stderr);
    ``flag``    a result in which the bad objects carry a flag (and NaN where
                nothing could be computed);
    ``correct`` a result that is right (checked against the expected value);
    ``warning`` a result the CLI warns about in one line (a missing key or
                column that changes results).
An ``internal`` outcome (any other exception, CLI exit 1) and a silent wrong
result are failures.  ``python tests/test_bad_inputs.py`` prints the counts by
outcome for the notes.
"""

import collections
import contextlib
import io as stdio
import os
import sys
from pathlib import Path

import numpy as np
import pytest
from astropy import units as u
from astropy.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parent))

import ksbcore  # noqa: E402
from ksbcore import cli, io, wfpc2  # noqa: E402
from ksbcore import flags as F  # noqa: E402
from ksbcore.errors import KsbcoreError  # noqa: E402
from ksbcore.pipeline import Params, Pipeline  # noqa: E402
from test_manifest import BAD_MANIFESTS  # noqa: E402

YY, XX = np.mgrid[:64, :64]
GALAXY = 1000 * np.exp(-((XX - 30.3) ** 2 / 6.0 + (YY - 31.6) ** 2 / 3.0) / 2)
GOOD = ksbcore.measure_moments(GALAXY, [30.0], [32.0], 2.0)


class Case:
    def __init__(self, name, expect, run, check=None):
        self.name, self.expect, self.run, self.check = name, expect, run, check


def _mm(*args, **kwargs):
    return lambda ws: ksbcore.measure_moments(*args, **kwargs)


def _flagged(bits):
    """Check: every row carries ``bits`` and NaN e1 (nothing passed off as a result)."""
    def check(table):
        flags = np.asarray(table["flags"])
        return bool(np.all(flags & bits) and np.all(~np.isfinite(table["e1"]) | (flags != 0)))
    return check


def _flagged_any(table):
    return bool(np.all(np.asarray(table["flags"]) != 0))


def _same_as_good(table):
    return bool(np.allclose(table["j11"], GOOD["j11"], rtol=1e-12) and table["flags"][0] == 0)


API_CASES = [
    Case("image 1-D", "error", _mm(np.ones(10), [1.0], [1.0], 2.0)),
    Case("image 3-D", "error", _mm(np.ones((2, 8, 8)), [1.0], [1.0], 2.0)),
    Case("image empty", "error", _mm(np.ones((0, 0)), [1.0], [1.0], 2.0)),
    Case("image strings", "error", _mm(np.full((8, 8), "a"), [1.0], [1.0], 2.0)),
    Case("image complex", "error", _mm(np.ones((8, 8), complex), [1.0], [1.0], 2.0)),
    Case("image object", "error", _mm(np.full((8, 8), None), [1.0], [1.0], 2.0)),
    Case("image a path string", "error", _mm("image.fits", [1.0], [1.0], 2.0)),
    Case("image None", "error", _mm(None, [1.0], [1.0], 2.0)),
    Case("image all NaN", "flag", _mm(np.full((64, 64), np.nan), [30.0], [32.0], 2.0), _flagged(F.NONFINITE)),
    Case("image inf pixel", "flag", _mm(np.where((XX == 30) & (YY == 32), np.inf, GALAXY), [30.0], [32.0], 2.0),
         _flagged(F.NONFINITE)),
    Case("image all zero", "flag", _mm(np.zeros((64, 64)), [30.0], [32.0], 2.0), _flagged(F.NONPOSITIVE_FLUX)),
    Case("image masked_all", "flag", _mm(np.ma.masked_all((64, 64)), [30.0], [32.0], 2.0), _flagged(F.MASKED)),
    Case("image half masked", "flag", _mm(np.ma.masked_array(GALAXY, mask=XX > 31), [30.0], [32.0], 2.0),
         _flagged(F.MASKED)),
    Case("image int dtype", "correct", _mm(GALAXY.astype(np.int64), [30.0], [32.0], 2.0),
         lambda t: t["flags"][0] == 0 and abs(t["j11"][0] - GOOD["j11"][0]) < 1e-2),
    Case("image big-endian", "correct", _mm(GALAXY.astype(">f8"), [30.0], [32.0], 2.0), _same_as_good),
    Case("image Quantity", "correct", _mm(GALAXY * u.adu, [30.0], [32.0], 2.0), _same_as_good),
    Case("x empty", "correct", _mm(GALAXY, [], [], 2.0), lambda t: len(t) == 0),
    Case("x scalar", "correct", _mm(GALAXY, 30.0, 32.0, 2.0), _same_as_good),
    Case("x and y lengths differ", "error", _mm(GALAXY, [30.0, 31.0], [32.0], 2.0)),
    Case("x 2-D", "error", _mm(GALAXY, [[30.0]], [[32.0]], 2.0)),
    Case("x strings", "error", _mm(GALAXY, ["30"], ["32"], 2.0)),
    Case("x booleans", "error", _mm(GALAXY, [True], [True], 2.0)),
    Case("x None", "error", _mm(GALAXY, None, [32.0], 2.0)),
    Case("x dict", "error", _mm(GALAXY, {"a": 1}, [32.0], 2.0)),
    Case("x NaN", "flag", _mm(GALAXY, [np.nan], [32.0], 2.0), _flagged(F.OFF_IMAGE)),
    Case("x inf", "flag", _mm(GALAXY, [np.inf], [32.0], 2.0), _flagged(F.OFF_IMAGE)),
    Case("x off image", "flag", _mm(GALAXY, [500.0], [32.0], 2.0), _flagged(F.OFF_IMAGE)),
    Case("x huge", "flag", _mm(GALAXY, [1e300], [32.0], 2.0), _flagged(F.OFF_IMAGE)),
    Case("x masked", "flag", _mm(GALAXY, np.ma.masked_all(1), [32.0], 2.0), _flagged(F.OFF_IMAGE)),
    Case("x in arcsec", "error", _mm(GALAXY, [30.0] * u.arcsec, [32.0] * u.arcsec, 2.0)),
    Case("x in pixels", "correct", _mm(GALAXY, [30.0] * u.pix, [32.0] * u.pix, 2.0 * u.pix), _same_as_good),
    Case("omega 0", "error", _mm(GALAXY, [30.0], [32.0], 0.0)),
    Case("omega negative", "error", _mm(GALAXY, [30.0], [32.0], -2.0)),
    Case("omega NaN", "error", _mm(GALAXY, [30.0], [32.0], np.nan)),
    Case("omega inf", "error", _mm(GALAXY, [30.0], [32.0], np.inf)),
    Case("omega 1e12", "flag", _mm(GALAXY, [30.0], [32.0], 1e12), _flagged(F.WEIGHT_TOO_LARGE)),
    Case("omega 1e300", "flag", _mm(GALAXY, [30.0], [32.0], 1e300), _flagged(F.WEIGHT_TOO_LARGE)),
    Case("omega 1000 on 64 px", "flag", _mm(GALAXY, [30.0], [32.0], 1000.0), _flagged(F.WEIGHT_TOO_LARGE)),
    Case("omega tiny", "flag", _mm(GALAXY, [30.0], [32.0], 1e-3), _flagged_any),
    Case("omega string", "error", _mm(GALAXY, [30.0], [32.0], "2")),
    Case("omega None", "error", _mm(GALAXY, [30.0], [32.0], None)),
    Case("omega arcmin", "error", _mm(GALAXY, [30.0], [32.0], 2 * u.arcmin)),
    Case("omega wrong length", "error", _mm(GALAXY, [30.0], [32.0], [2.0, 3.0])),
    Case("variance negative", "error", _mm(GALAXY, [30.0], [32.0], 2.0, variance=-1.0)),
    Case("variance NaN", "error", _mm(GALAXY, [30.0], [32.0], 2.0, variance=np.nan)),
    Case("variance wrong shape", "error", _mm(GALAXY, [30.0], [32.0], 2.0, variance=np.ones((3, 3)))),
    Case("variance string", "error", _mm(GALAXY, [30.0], [32.0], 2.0, variance="25")),
    Case("variance map NaN pixel", "flag",
         _mm(GALAXY, [30.0], [32.0], 2.0, variance=np.where((XX == 30) & (YY == 32), np.nan, 1.0)),
         _flagged(F.NONFINITE)),
    Case("mask wrong shape", "error", _mm(GALAXY, [30.0], [32.0], 2.0, mask=np.ones((3, 3), bool))),
    Case("mask floats", "error", _mm(GALAXY, [30.0], [32.0], 2.0, mask=np.ones((64, 64)) * 0.5)),
    Case("mask all", "flag", _mm(GALAXY, [30.0], [32.0], 2.0, mask=np.ones((64, 64), bool)), _flagged(F.MASKED)),
    Case("max_iter negative", "error", _mm(GALAXY, [30.0], [32.0], 2.0, max_iter=-1)),
    Case("max_iter float", "error", _mm(GALAXY, [30.0], [32.0], 2.0, max_iter=1.5)),
    Case("centroid_tol 0", "error", _mm(GALAXY, [30.0], [32.0], 2.0, centroid_tol=0.0)),
    Case("stamp_radius 0", "error", _mm(GALAXY, [30.0], [32.0], 2.0, stamp_radius=0)),
    Case("stamp_radius 10**30", "flag", _mm(GALAXY, [30.0], [32.0], 2.0, stamp_radius=10**30),
         _flagged(F.WEIGHT_TOO_LARGE)),
    Case("psf_moments missing columns", "error", lambda ws: ksbcore.psf_moments(Table({"j11": [1.0]}), 2.0)),
    Case("psf_moments omega_star 0", "error", lambda ws: ksbcore.psf_moments(GOOD, 0.0)),
    Case("psf_moments omega_star string", "error", lambda ws: ksbcore.psf_moments(GOOD, "2")),
    Case("psf_moments omega_star length", "error", lambda ws: ksbcore.psf_moments(GOOD, [2.0, 2.0])),
    Case("psf_moments omega_star arcsec", "error", lambda ws: ksbcore.psf_moments(GOOD, 2.0 * u.arcsec)),
    Case("correct stages xyz", "error", lambda ws: ksbcore.correct(GOOD, ksbcore.psf_moments(GOOD, 2.0),
                                                                     stages="xyz")),
    Case("correct stages out of order", "error",
         lambda ws: ksbcore.correct(GOOD, ksbcore.psf_moments(GOOD, 2.0), stages="ia")),
    Case("correct method unknown", "error",
         lambda ws: ksbcore.correct(GOOD, ksbcore.psf_moments(GOOD, 2.0), method="best")),
    Case("correct psf rows mismatch", "error",
         lambda ws: ksbcore.correct(GOOD, ksbcore.psf_moments(Table(np.concatenate([GOOD, GOOD])), 2.0))),
    Case("correct no psf", "error", lambda ws: ksbcore.correct(GOOD, None, stages="dai")),
    Case("correct phi shape", "error",
         lambda ws: ksbcore.correct(GOOD, ksbcore.psf_moments(GOOD, 2.0), phi=np.zeros((3, 3)))),
    Case("correct phi strings", "error",
         lambda ws: ksbcore.correct(GOOD, ksbcore.psf_moments(GOOD, 2.0), phi=[["a", "b"], ["c", "d"]])),
    Case("correct galaxy table lacks columns", "error",
         lambda ws: ksbcore.correct(Table({"j11": [1.0]}), ksbcore.psf_moments(GOOD, 2.0))),
    Case("correct a dict", "correct", lambda ws: ksbcore.correct(dict(GOOD), ksbcore.psf_moments(GOOD, 2.0)),
         lambda t: len(t) == 1 and t["flags"][0] == 0),
    Case("correct None", "error", lambda ws: ksbcore.correct(None, ksbcore.psf_moments(GOOD, 2.0))),
    Case("correct a list", "error", lambda ws: ksbcore.correct([1, 2], ksbcore.psf_moments(GOOD, 2.0))),
    Case("psf_moments None", "error", lambda ws: ksbcore.psf_moments(None, 2.0)),
    Case("psf_moments an array", "error", lambda ws: ksbcore.psf_moments(np.ones(3), 2.0)),
    Case("shear None", "error", lambda ws: ksbcore.shear(None)),
    Case("shear a list", "error", lambda ws: ksbcore.shear([1, 2])),
    Case("shear missing columns", "error", lambda ws: ksbcore.shear({"e1": [0.1]})),
    Case("shear weights length", "error",
         lambda ws: ksbcore.shear({"e1": [0.1], "e2": [0.0], "lam": [0.0], "mu1": [0.0], "mu2": [0.0],
                                   "flags": [0]}, weights=[1.0, 2.0])),
    Case("shear weights strings", "error",
         lambda ws: ksbcore.shear({"e1": [0.1], "e2": [0.0], "lam": [0.0], "mu1": [0.0], "mu2": [0.0],
                                   "flags": [0]}, weights=["1"])),
    Case("shear columns of different lengths", "error",
         lambda ws: ksbcore.shear({"e1": [0.1, 0.2], "e2": [0.0], "lam": [0.0, 0.0], "mu1": [0.0, 0.0],
                                   "mu2": [0.0, 0.0], "flags": [0, 0]})),
    Case("rotate_ellipticity lengths", "error",
         lambda ws: ksbcore.rotate_ellipticity([0.1, 0.2], [0.0, 0.0], [1.0, 2.0, 3.0], [1.0, 2.0])),
    Case("rotate_ellipticity strings", "error",
         lambda ws: ksbcore.rotate_ellipticity(["0.1"], [0.0], [1.0], [1.0])),
    Case("distortion_matrix chip 5", "error", lambda ws: wfpc2.distortion_matrix(5, [1.0], [1.0])),
    Case("distortion_matrix lengths", "error", lambda ws: wfpc2.distortion_matrix(3, [1.0, 2.0], [1.0, 2.0, 3.0])),
    Case("distortion_matrix arcsec", "error", lambda ws: wfpc2.distortion_matrix(3, [1.0] * u.arcsec, [1.0])),
    Case("read_catalogue 0 rows", "error", lambda ws: io.read_catalogue(ws["empty_cat"])),
    Case("read_catalogue NaN x", "error", lambda ws: io.read_catalogue(ws["nan_cat"])),
    Case("read_catalogue string x", "error", lambda ws: io.read_catalogue(ws["str_cat"])),
    Case("read_catalogue garbage", "error", lambda ws: io.read_catalogue(ws["garbage_cat"])),
    Case("read_catalogue a directory", "error", lambda ws: io.read_catalogue(ws["root"])),
    Case("read_chip_images a directory", "error", lambda ws: io.read_chip_images(ws["root"])),
    Case("read_chip_images a table", "error", lambda ws: io.read_chip_images(ws["table_fits"])),
    Case("read_chip_images empty file", "error", lambda ws: io.read_chip_images(ws["empty_file"])),
    Case("load_dataset a file", "error", lambda ws: io.load_dataset(ws["image"])),
    Case("Pipeline a number", "error", lambda ws: Pipeline(42)),
    Case("Pipeline a missing directory", "error", lambda ws: Pipeline(ws["root"] / "nope")),
    Case("Params omega_star a string", "error", lambda ws: Params(omega_star="2")),
    Case("Params fit_order 2.5", "error", lambda ws: Params(fit_order=2.5)),
    Case("Params method a number", "error", lambda ws: Params(method=3)),
    Case("Params chips strings", "error", lambda ws: Params(chips=["a"])),
    Case("Params omega_min NaN", "error", lambda ws: Params(omega_min=float("nan"))),
]


def _truncated_cases():
    """The valid 2-chip image cut at many points: each read is an error or exactly the complete chips."""
    cases = []
    for cut in (1, 80, 2879, 2880, 2881, 5760, 5761, 8000, 11520, 20000, 25000, -2880, -1):
        def run(ws, cut=cut):
            return io.read_chip_images(ws[f"truncated_{cut}"])

        def check(images):
            return all(np.array_equal(im.data, TWO_CHIPS[c]) for c, im in images.items())
        cases.append(Case(f"FITS truncated at {cut}", "error", run, check))
    return cases


def _cli(*argv):
    return lambda ws: tuple(a.format(**{k: str(v) for k, v in ws.items()}) for a in argv)


CLI_CASES = [
    Case("measure missing image", "error", _cli("measure", "{root}/nope.fits", "{cat}", "-o", "{out}")),
    Case("measure image is a directory", "error", _cli("measure", "{root}", "{cat}", "-o", "{out}")),
    Case("measure image empty file", "error", _cli("measure", "{empty_file}", "{cat}", "-o", "{out}")),
    Case("measure image is a table", "error", _cli("measure", "{table_fits}", "{cat}", "-o", "{out}")),
    Case("measure catalogue 0 rows", "error", _cli("measure", "{image}", "{empty_cat}", "-o", "{out}")),
    Case("measure catalogue NaN x", "error", _cli("measure", "{image}", "{nan_cat}", "-o", "{out}")),
    Case("measure catalogue strings", "error", _cli("measure", "{image}", "{str_cat}", "-o", "{out}")),
    Case("measure catalogue garbage", "error", _cli("measure", "{image}", "{garbage_cat}", "-o", "{out}")),
    Case("measure catalogue off image", "error", _cli("measure", "{image}", "{off_cat}", "-o", "{out}")),
    Case("measure catalogue unknown chip", "error", _cli("measure", "{image}", "{chip9_cat}", "-o", "{out}")),
    Case("measure --omega 0", "error", _cli("measure", "{image}", "{cat}", "-o", "{out}", "--omega", "0")),
    Case("measure --omega -1", "error", _cli("measure", "{image}", "{cat}", "-o", "{out}", "--omega", "-1")),
    Case("measure --omega nan", "error", _cli("measure", "{image}", "{cat}", "-o", "{out}", "--omega", "nan")),
    Case("measure --omega inf", "error", _cli("measure", "{image}", "{cat}", "-o", "{out}", "--omega", "inf")),
    Case("measure --omega abc", "error", _cli("measure", "{image}", "{cat}", "-o", "{out}", "--omega", "abc")),
    Case("measure --omega 1e12", "flag", _cli("measure", "{image}", "{cat}", "-o", "{out}", "--omega", "1e12")),
    Case("measure --noise -1", "error", _cli("measure", "{image}", "{cat}", "-o", "{out}", "--noise", "-1")),
    Case("measure --noise nan", "error", _cli("measure", "{image}", "{cat}", "-o", "{out}", "--noise", "nan")),
    Case("measure --omega-from-area without area", "error",
         _cli("measure", "{image}", "{cat}", "-o", "{out}", "--omega-from-area")),
    Case("measure -o the image", "error", _cli("measure", "{image}", "{cat}", "-o", "{image}", "--overwrite")),
    Case("measure -o the catalogue", "error", _cli("measure", "{image}", "{cat}", "-o", "{cat}", "--overwrite")),
    Case("measure -o /dev/null", "error", _cli("measure", "{image}", "{cat}", "-o", "/dev/null", "--overwrite")),
    Case("measure -o a directory", "error", _cli("measure", "{image}", "{cat}", "-o", "{root}", "--overwrite")),
    Case("measure -o existing", "error", _cli("measure", "{image}", "{cat}", "-o", "{existing}")),
    Case("measure -o under a file", "error", _cli("measure", "{image}", "{cat}", "-o", "{image}/x.ecsv")),
    Case("measure image truncated in a header", "error",
         _cli("measure", "{truncated_2881}", "{cat}", "-o", "{out}")),
    Case("measure image truncated in the data", "error",
         _cli("measure", "{truncated_8000}", "{cat}", "-o", "{out}")),
    Case("measure image missing its last padding byte", "correct",
         _cli("measure", "{truncated_-1}", "{cat}", "-o", "{out}")),
    Case("measure good", "correct", _cli("measure", "{image}", "{cat}", "-o", "{out}")),
    Case("run --data missing", "error", _cli("run", "--data", "{root}/nope", "--out", "{outdir}", "--quiet")),
    Case("run --data a file", "error", _cli("run", "--data", "{image}", "--out", "{outdir}", "--quiet")),
    Case("run --data without manifest", "error", _cli("run", "--data", "{root}", "--out", "{outdir}", "--quiet")),
    Case("run --fit-order -1", "error", _cli("run", "--data", "{tiny}", "--out", "{outdir}", "--fit-order", "-1")),
    Case("run --fit-order 1000", "error", _cli("run", "--data", "{tiny}", "--out", "{outdir}", "--fit-order",
                                               "1000", "--quiet")),
    Case("run --omega-star 0", "error", _cli("run", "--data", "{tiny}", "--out", "{outdir}", "--omega-star", "0")),
    Case("run --omega-star nan", "error", _cli("run", "--data", "{tiny}", "--out", "{outdir}", "--omega-star",
                                               "nan")),
    Case("run --omega-star 1e12", "error", _cli("run", "--data", "{tiny}", "--out", "{outdir}", "--omega-star",
                                                "1e12", "--quiet")),
    Case("run --method best", "error", _cli("run", "--data", "{tiny}", "--out", "{outdir}", "--method", "best")),
    Case("run --out the data", "error", _cli("run", "--data", "{tiny}", "--out", "{tiny}", "--quiet")),
    Case("run --out a file", "error", _cli("run", "--data", "{tiny}", "--out", "{image}", "--quiet")),
    Case("run --out a directory of other files", "error",
         _cli("run", "--data", "{tiny}", "--out", "{root}", "--quiet", "--overwrite")),
    Case("simulate --pointings 0", "error", _cli("simulate", "--out", "{outdir}", "--pointings", "0")),
    Case("simulate --pointings -1", "error", _cli("simulate", "--out", "{outdir}", "--pointings", "-1")),
    Case("simulate --pointings 10**9", "error", _cli("simulate", "--out", "{outdir}", "--pointings", "1000000000")),
    Case("simulate --seed -1", "error", _cli("simulate", "--out", "{outdir}", "--seed", "-1")),
    Case("simulate --seed 2**70", "error", _cli("simulate", "--out", "{outdir}", "--seed", str(2**70))),
    Case("simulate --out a file", "error", _cli("simulate", "--out", "{image}")),
    Case("simulate --out a directory of other files", "error", _cli("simulate", "--out", "{root}", "--overwrite")),
    Case("simulate over the shipped data", "error", _cli("simulate")),
]


def _manifest_cases():
    cases = []
    for index, (text, _) in enumerate(BAD_MANIFESTS):
        def run(ws, text=text, index=index):
            directory = ws["root"] / f"manifest_{index}"
            directory.mkdir(exist_ok=True)
            for name in ("s.fits", "s.ecsv"):
                if not (directory / name).exists():
                    os.link(ws["small_image"], directory / "s.fits") if name == "s.fits" else \
                        os.link(ws["small_cat"], directory / "s.ecsv")
            (directory / "dataset.toml").write_text(text)
            return ("run", "--data", str(directory), "--out", str(ws["root"] / f"mout_{index}"), "--quiet")
        cases.append(Case(f"manifest {index}: {text.splitlines()[0][:40]}", "error", run))
    return cases


def _corrupted(label, change):
    """A CLI case: ``ksbcore run`` on a hard-linked copy of the tiny data set with one file changed."""
    def run(ws):
        import shutil

        copy = ws["root"] / f"corrupt_{label}"
        if not copy.exists():
            shutil.copytree(ws["tiny"], copy, copy_function=os.link)
            change(copy)
        return ("run", "--data", str(copy), "--out", str(ws["root"] / f"cout_{label}"), "--quiet", "--fit-order", "3")
    return run


def _replace_table(relative, edit):
    def change(copy):
        table = Table.read(copy / relative)
        io.write_table(edit(table), copy / relative, overwrite=True)  # a new inode: the link is not touched
    return change


def _truncate(relative, keep):
    def change(copy):
        data = (copy / relative).read_bytes()
        (copy / relative).unlink()
        (copy / relative).write_bytes(data[:keep])
    return change


def _drop_chip(relative, chip):
    def change(copy):
        images = {c: im.data for c, im in io.read_chip_images(copy / relative).items() if c != chip}
        (copy / relative).unlink()
        io.write_chip_images(copy / relative, images)
    return change


def _nan_image(relative):
    def change(copy):
        images = {c: np.full_like(im.data, np.nan) for c, im in io.read_chip_images(copy / relative).items()}
        (copy / relative).unlink()
        io.write_chip_images(copy / relative, images)
    return change


DATASET_CASES = [
    Case("data set: galaxy catalogue without area", "warning",
         _corrupted("noarea", _replace_table("p01/catalogue.ecsv", lambda t: t[[c for c in t.colnames if c != "area"]]))),
    Case("data set: galaxy catalogue with 0 rows", "error",
         _corrupted("norows", _replace_table("p01/catalogue.ecsv", lambda t: t[:0]))),
    Case("data set: galaxy catalogue names chip 9", "error",
         _corrupted("chip9", _replace_table("p01/catalogue.ecsv", lambda t: _set(t, "chip", 9)))),
    Case("data set: star catalogue NaN positions", "error",
         _corrupted("nanstars", _replace_table("m4/catalogue.ecsv", lambda t: _set(t, "x", np.nan)))),
    Case("data set: truth without gamma2_true", "error",
         _corrupted("truthcols", _replace_table("truth/shear_truth.ecsv",
                                                lambda t: t[[c for c in t.colnames if c != "gamma2_true"]]))),
    Case("data set: star image truncated", "error", _corrupted("trunc_star", _truncate("m4/image.fits", 100000))),
    Case("data set: galaxy image truncated", "error", _corrupted("trunc_gal", _truncate("p01/image.fits", 5000))),
    Case("data set: galaxy image lacks a chip", "error", _corrupted("nochip", _drop_chip("p01/image.fits", 4))),
    Case("data set: every star pixel NaN", "error",
         _corrupted("nanpix", lambda copy: [_nan_image(f"{d}/image.fits")(copy) for d in ("m4", "ngc6572")])),
]


def _set(table, column, value):
    table[column] = np.full(len(table), value, dtype=np.asarray(table[column]).dtype
                            if not isinstance(value, float) else float)
    return table


# chip 3: a galaxy on a sky of 1 (ksbcore measure subtracts the sky, as ksbcore run: a flat chip has no object)
TWO_CHIPS = {2: np.arange(64 * 64, dtype=np.float32).reshape(64, 64), 3: (1 + GALAXY).astype(np.float32)}
CASES = API_CASES + _truncated_cases() + CLI_CASES + DATASET_CASES + _manifest_cases()


def _workspace(root, tiny):
    root = Path(root)
    ws = {"root": root, "tiny": tiny}
    image = root / "image.fits"
    io.write_chip_images(image, {3: GALAXY})
    ws["image"] = image
    data = image.read_bytes()
    io.write_chip_images(root / "two.fits", TWO_CHIPS)
    two = (root / "two.fits").read_bytes()
    for cut in (1, 80, 2879, 2880, 2881, 5760, 5761, 8000, 11520, 20000, 25000, -2880, -1):
        path = root / f"truncated_{cut}.fits"
        path.write_bytes(two[:cut])
        ws[f"truncated_{cut}"] = path
    del data
    tables = {
        "cat": Table({"x": [30.0], "y": [32.0], "chip": [3]}),
        "empty_cat": Table({"x": np.zeros(0), "y": np.zeros(0), "chip": np.zeros(0, int)}),
        "nan_cat": Table({"x": [np.nan], "y": [32.0], "chip": [3]}),
        "str_cat": Table({"x": ["a"], "y": ["b"], "chip": [3]}),
        "off_cat": Table({"x": [300.0], "y": [32.0], "chip": [3]}),
        "chip9_cat": Table({"x": [30.0], "y": [32.0], "chip": [9]}),
    }
    for key, table in tables.items():
        ws[key] = root / f"{key}.ecsv"
        io.write_table(table, ws[key])
    ws["garbage_cat"] = root / "garbage.ecsv"
    ws["garbage_cat"].write_text("# %ECSV 1.0\n---\nnot yaml: [\n")
    ws["table_fits"] = root / "table.fits"
    io.write_table(tables["cat"], ws["table_fits"])
    ws["empty_file"] = root / "empty.fits"
    ws["empty_file"].write_bytes(b"")
    ws["existing"] = root / "existing.ecsv"
    ws["existing"].write_text("keep")
    ws["out"] = root / "out.ecsv"
    ws["outdir"] = root / "outdir"
    ws["small_image"] = root / "small.fits"
    io.write_chip_images(ws["small_image"], {2: np.zeros((8, 8))})
    ws["small_cat"] = root / "small.ecsv"
    io.write_table(Table({"x": [1.0], "y": [1.0], "chip": [2]}), ws["small_cat"])
    return ws


def evaluate(case, ws):
    """Run one case; return (outcome, detail): outcome in error, flag, correct, internal, wrong."""
    try:
        result = case.run(ws)
    except KsbcoreError as exc:
        one_line = "\n" not in str(exc) and str(exc)
        return ("error" if one_line else "internal"), str(exc)
    except Exception as exc:  # noqa: BLE001 - the table's point
        return "internal", f"{type(exc).__name__}: {exc}"
    if isinstance(result, tuple) and result and isinstance(result[0], str):  # a CLI command line
        err, out = stdio.StringIO(), stdio.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            try:
                status = cli.main(list(result))
            except SystemExit as exc:  # argparse rejects the value: its usage line + one error line, exit 2
                status = exc.code
        lines = [line for line in err.getvalue().splitlines() if line.strip()]
        if status == 2:
            # one error line; argparse's own rejections put its usage lines before it
            # one error line; argparse's own rejections put its usage lines before it, and
            # warnings come one line each before it
            errors = [line for line in lines if line.startswith(f"ksbcore {result[0]}: error:")]
            others = [line for line in lines if line not in errors
                      and not line.startswith(f"ksbcore {result[0]}: warning:")]
            ok = len(errors) == 1 and lines[-1] == errors[0] and (not others or others[0].startswith("usage:"))
            return ("error" if ok else "internal"), errors[0] if errors else err.getvalue().strip()
        if status != 0:
            return "internal", err.getvalue().strip()
        if case.expect == "warning":
            warned = [line for line in lines if line.startswith(f"ksbcore {result[0]}: warning:")]
            return ("warning" if warned else "wrong"), (warned or [""])[0]
        if case.expect == "flag":
            table = Table.read(ws["out"])
            ws["out"].unlink()
            return ("flag" if _flagged_any(table) else "wrong"), out.getvalue().strip()
        if ws["out"].exists():
            table = Table.read(ws["out"])
            ws["out"].unlink()
            return ("correct" if table["flags"][0] == 0 else "wrong"), ""
        return "correct", out.getvalue().strip()
    if case.check is None:
        return "wrong", "returned a result where an error was expected"
    if not case.check(result):
        return "wrong", "result failed its check"
    if case.expect == "flag" or (hasattr(result, "colnames") and "flags" in result.colnames
                                 and np.any(np.asarray(result["flags"]) != 0)):
        return "flag", ""
    return "correct", ""


@pytest.fixture(scope="module")
def workspace(tmp_path_factory, tiny_dataset):
    return _workspace(tmp_path_factory.mktemp("bad_inputs"), tiny_dataset)


def test_there_are_at_least_100_cases():
    assert len(CASES) >= 100 and len({c.name for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input(case, workspace):
    outcome, detail = evaluate(case, workspace)
    assert outcome not in ("internal", "wrong"), f"{case.name}: {outcome}: {detail}"
    if case.name.startswith("FITS truncated"):
        assert outcome in ("error", "correct"), detail
    else:
        assert outcome == case.expect, f"{case.name}: expected {case.expect}, got {outcome}: {detail}"


def main():
    """Print the table of outcomes (for the notes)."""
    import tempfile

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from conftest import tiny_dataset as tiny_fixture  # noqa: F401 - documentation of where it comes from

    with tempfile.TemporaryDirectory() as tmp:
        tiny = Path(tmp) / "tiny"
        _tiny_dataset(tiny)
        ws = _workspace(Path(tmp) / "ws", tiny) if (Path(tmp) / "ws").mkdir() is None else None
        counts = collections.Counter()
        by_kind = collections.defaultdict(collections.Counter)
        for case in CASES:
            outcome, detail = evaluate(case, ws)
            counts[outcome] += 1
            kind = ("FITS" if case.name.startswith("FITS") else "manifest" if case.name.startswith("manifest")
                    else "CLI" if case in CLI_CASES else "data set" if case in DATASET_CASES else "API")
            by_kind[kind][outcome] += 1
            print(f"{outcome:8s} {case.name}: {detail[:110]}")
    print()
    print(f"{len(CASES)} bad inputs:", ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    for kind, c in by_kind.items():
        print(f"  {kind}: " + ", ".join(f"{k} {v}" for k, v in sorted(c.items())))
    print(f"internal errors: {counts['internal']}, silent wrong results: {counts['wrong']}")


def _tiny_dataset(path):
    """The conftest's tiny data set, written outside pytest."""
    import conftest

    class _Factory:
        def mktemp(self, name):
            path.mkdir(parents=True, exist_ok=True)
            return path
    conftest.tiny_dataset.__wrapped__(_Factory())


if __name__ == "__main__":
    main()
