"""The instrument seam: a second camera (one 2048 x 4096 chip, no camera
distortion) runs the whole chain, from its manifest to stats.ecsv and the shear,
and the dashboard.

The data set is made from closed forms (Gaussian stars with a known PSF
covariance that is tangential about the chip centre, Gaussian galaxies in
rings of 8 position angles with a known shear), as the WFPC2 fixture of
conftest.py, on a chip whose centre is (1023.5, 2047.5).
"""

import numpy as np
import pytest
from astropy.table import Table
from bokeh.document import Document
from bokeh.models import Plot, Range1d
from numpy.testing import assert_allclose

import conftest
from dashboard import tabs
from dashboard.app import build_page
from ksbcore import instrument, psfmodel
from ksbcore.cli import main
from ksbcore.errors import DataError
from ksbcore.io import write_chip_images, write_manifest, write_table
from ksbcore.pipeline import Params, Pipeline
from ksbcore.wfpc2 import WFPC2

SHAPE = (2048, 4096)  # (nx, ny) pixels
CENTER = ((SHAPE[0] - 1) / 2, (SHAPE[1] - 1) / 2)
RADIUS = 2000.0  # px at which the PSF ellipticity reaches E_EDGE
E_EDGE = 0.06
SHEAR = (0.03, -0.02)
TESTCAM = instrument.Camera("TESTCAM", SHAPE, 0.05)


@pytest.fixture(scope="module", autouse=True)
def registered_camera():
    """TESTCAM is known to data sets while this module runs (the manifest's
    instrument choices, and the README's schema, are the registered ones)."""
    instrument.register(TESTCAM)
    yield TESTCAM
    instrument.unregister(TESTCAM.name)


def psf_covariance(x, y):
    """Tangential PSF ellipticity growing as r^2 about the chip centre."""
    dx, dy = np.asarray(x, float) - CENTER[0], np.asarray(y, float) - CENTER[1]
    r2 = dx**2 + dy**2
    phi = np.arctan2(dy, dx)
    amp = -E_EDGE * r2 / RADIUS**2
    e1, e2 = amp * np.cos(2 * phi), amp * np.sin(2 * phi)
    g2 = conftest.PSF_G**2
    P = np.empty(np.shape(x) + (2, 2))
    P[..., 0, 0], P[..., 1, 1] = g2 * (1 + e1), g2 * (1 - e1)
    P[..., 0, 1] = P[..., 1, 0] = g2 * e2
    return P


def _image(x, y, cov, flux, rng, half=15):
    image = conftest.render((SHAPE[1], SHAPE[0]), x, y, cov, flux, half=half)
    return (image + rng.normal(0, conftest.NOISE, image.shape)).astype(np.float32)


@pytest.fixture(scope="module")
def camera_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("testcam")
    rng = np.random.default_rng(77)
    xs, ys = np.meshgrid(np.linspace(100, SHAPE[0] - 100, 8), np.linspace(100, SHAPE[1] - 100, 16))
    x, y = xs.ravel() + rng.uniform(-20, 20, xs.size), ys.ravel() + rng.uniform(-20, 20, xs.size)
    (root / "stars").mkdir()
    write_chip_images(root / "stars" / "image.fits",
                      {1: _image(x, y, psf_covariance(x, y), np.full(x.size, conftest.STAR_FLUX), rng)})
    write_table(Table({"x": x, "y": y, "chip": np.ones(x.size, int), "mag": np.full(x.size, 20.0)}),
                root / "stars" / "catalogue.ecsv")
    # galaxies: rings of 8 angles cancel the intrinsic ellipticities
    angles = np.arange(8) * np.pi / 8
    d, e, a = (v.ravel() for v in np.meshgrid((1.6, 2.4), (0.2, 0.45), angles, indexing="ij"))
    d, e, a = np.tile(d, 4), np.tile(e, 4), np.tile(a, 4)
    n = d.size
    gx, gy = np.meshgrid(np.linspace(150, SHAPE[0] - 150, 8), np.linspace(150, SHAPE[1] - 150, 16))
    x, y = gx.ravel()[:n] + rng.uniform(-5, 5, n), gy.ravel()[:n] + rng.uniform(-5, 5, n)
    e1, e2 = e * np.cos(2 * a), e * np.sin(2 * a)
    sigma = d[:, None, None] ** 2 * np.stack([np.stack([1 + e1, e2], -1), np.stack([e2, 1 - e1], -1)], -2)
    lens = np.array([[1 + SHEAR[0], SHEAR[1]], [SHEAR[1], 1 - SHEAR[0]]])
    observed = lens @ sigma @ lens.T + psf_covariance(x, y)
    (root / "p1").mkdir()
    write_chip_images(root / "p1" / "image.fits",
                      {1: _image(x, y, observed, np.full(n, conftest.GALAXY_FLUX), rng, half=20)})
    dprime = np.sqrt(0.5 * (observed[:, 0, 0] + observed[:, 1, 1]))
    write_table(Table({"x": x, "y": y, "chip": np.ones(n, int), "area": np.pi * (1.5 * dprime) ** 2,
                       "id": np.arange(n)}), root / "p1" / "catalogue.ecsv")
    write_table(Table(rows=[("1", 1, *SHEAR)], names=("pointing", "chip", "gamma1_true", "gamma2_true")),
                root / "truth.ecsv")
    write_manifest(root, {"name": "one-chip test camera", "simulated": True, "instrument": "TESTCAM",
                          "truth": "truth.ecsv",
                          "fields": [{"name": "S", "kind": "stars", "image": "stars/image.fits",
                                      "catalogue": "stars/catalogue.ecsv", "saturation_dn": 1e9},
                                     {"name": "p1", "kind": "galaxies", "pointing": "1", "image": "p1/image.fits",
                                      "catalogue": "p1/catalogue.ecsv"}]})
    return root


PARAMS = Params(fit_order=3)


@pytest.fixture(scope="module")
def result(camera_dataset):
    return Pipeline(camera_dataset).run(PARAMS)


def test_the_manifest_names_the_instrument(camera_dataset):
    pipe = Pipeline(camera_dataset)
    assert pipe.instrument is TESTCAM
    resolved = pipe.resolve(PARAMS)
    # WFPC2's default chips and distortion become the camera's
    assert resolved.chips == (1,) and resolved.distortion == "none" and resolved.star_fields == ("S",)
    with pytest.raises(DataError, match=r"TESTCAM has no chip\(s\) \[2\]"):
        pipe.resolve(Params(chips=(1, 2)))
    with pytest.raises(DataError, match="TESTCAM has no camera-distortion solution 'cubic'"):
        pipe.resolve(Params(distortion="cubic"))


def test_geometry_of_the_camera():
    assert "TESTCAM" in instrument.names() and "WFPC2" in instrument.names()
    assert TESTCAM.chip_center(1) == CENTER
    assert TESTCAM.corner_radius() == pytest.approx(np.hypot(1024, 2048))
    x, y = TESTCAM.chip_grid(1, 50)
    assert x.min() == pytest.approx(CENTER[0] - (x.max() - CENTER[0])) and y.max() < SHAPE[1]
    assert len(np.unique(x)) == SHAPE[0] // 50 and len(np.unique(y)) == SHAPE[1] // 50
    # WFPC2 through the same interface gives its own numbers
    assert WFPC2.chip_center(3) == (399.5, 399.5) and WFPC2.chip_shape(2) == (800, 800)
    assert WFPC2.science_chips == (2, 3, 4) and "trauger" in WFPC2.distortion_solutions


def test_mosaic_layout_of_the_camera_and_of_wfpc2():
    # a chip's outline is its pixel edges, half a pixel outside the pixel centres
    X, Y = TESTCAM.chip_outline(1)
    assert list(X) == [-0.5, SHAPE[0] - 0.5, SHAPE[0] - 0.5, -0.5, -0.5]
    assert list(Y) == [-0.5, -0.5, SHAPE[1] - 0.5, SHAPE[1] - 0.5, -0.5]
    # the mosaic range is a square about the chips, with the margin asked for
    (x0, x1), (y0, y1) = TESTCAM.mosaic_bounds(margin=0.05)
    assert x1 - x0 == pytest.approx(1.1 * SHAPE[1]) and y1 - y0 == pytest.approx(1.1 * SHAPE[1])
    assert (x0 + x1) / 2 == pytest.approx(CENTER[0]) and (y0 + y1) / 2 == pytest.approx(CENTER[1])
    assert TESTCAM.reference_position() == (1, *CENTER) and TESTCAM.mosaic_unit == "px"
    # WFPC2's chevron: each WF chip spans 800 px from the 20 px gap at the apex, in its own quadrant
    (x0, x1), (y0, y1) = WFPC2.mosaic_bounds(WFPC2.science_chips, margin=0.0)
    assert x1 - x0 == pytest.approx(2 * 820.5, abs=2) and y1 - y0 == pytest.approx(x1 - x0)
    assert WFPC2.reference_position() == (2, 100.0, 100.0) and WFPC2.mosaic_unit == "WF px"


def test_the_dashboard_shows_the_camera(camera_dataset):
    """Every tab builds on the camera's data set, with the camera's chips, mosaic and radii:
    the dashboard holds no WFPC2 number."""
    dash = build_page(["app.py", "--data", str(camera_dataset)]).dashboard
    root = dash.__panel__().get_root(Document())
    assert dash.state.chips == [1] and dash.state.distortion == "none"
    figures = {}
    for tab in tabs.TABS:  # a tab's figures are in the document while it is on show
        dash.state.view = tab.name
        assert dash.message == "", (tab.name, dash.message)
        figures.update({m.name: m for m in root.references() if isinstance(m, Plot)})
    whiskers = figures["stars_0"]
    assert whiskers.x_range.start < -0.5 and whiskers.x_range.end > SHAPE[0] - 0.5
    assert whiskers.y_range.start < -0.5 and whiskers.y_range.end > SHAPE[1] - 0.5
    profile = figures["inst_e1r"]
    assert isinstance(profile.x_range, Range1d) and profile.x_range.end > TESTCAM.corner_radius() > 2000


def test_psf_model_on_the_rectangular_chip(result, tmp_path):
    grid = result.psf_grid
    P = psf_covariance(grid["x"], grid["y"])
    e1 = (P[:, 0, 0] - P[:, 1, 1]) / (P[:, 0, 0] + P[:, 1, 1])
    e2 = 2 * P[:, 0, 1] / (P[:, 0, 0] + P[:, 1, 1])
    inner = (np.abs(grid["x"] - CENTER[0]) < 900) & (np.abs(grid["y"] - CENTER[1]) < 1900)
    assert_allclose(grid["e1"][inner], e1[inner], atol=3e-3, rtol=0)
    assert_allclose(grid["e2"][inner], e2[inner], atol=3e-3, rtol=0)
    # saved and loaded back by its type name, with the chip's shape
    table = result.fitted_psf.to_table()
    assert table.meta["psf_field"] == "polynomial" and table.meta["chip_size"] == list(SHAPE)
    path = tmp_path / "psf.ecsv"
    write_table(table, path)
    back = psfmodel.load(Table.read(path))
    ev_a, ev_b = result.fitted_psf.evaluate(1, grid["x"], grid["y"]), back.evaluate(1, grid["x"], grid["y"])
    assert_allclose(ev_b["p11"], ev_a["p11"], rtol=1e-13, atol=0)


def test_rotated_ellipticities_about_the_camera_s_chip_centre(result):
    """The PSF is tangential about (1023.5, 2047.5): the raw stars' <e1r> is
    negative there; the self-corrected stars are round."""
    by = {(r["sample"], r["corrections"]): r for r in result.stats}
    raw, corrected = by[("stars S", "")], by[("stars S", "d,a")]
    assert raw["e1r"] < -0.01, dict(raw)
    assert abs(corrected["e1r"]) < 2e-3 and abs(corrected["e1"]) < 2e-3, dict(corrected)
    assert by[("camera distortion", "")]["e1r"] == 0.0
    prof = result.profiles[("stars S", "")]
    assert prof["r_hi"][-1] == pytest.approx(np.hypot(1024, 2048))


def test_shear_recovered_on_the_camera(result):
    (row,) = result.shear
    assert row["chip"] == 1 and row["n"] > 30
    for k in (1, 2):
        got, true = row[f"gamma{k}"], row[f"gamma{k}_true"]
        assert abs(got - true) < 0.05 * abs(true) + 3 * row[f"gamma{k}_err"] + 1e-3, (k, got, true)


def test_cli_runs_the_camera(camera_dataset, tmp_path):
    out = tmp_path / "out"
    assert main(["run", "--data", str(camera_dataset), "--out", str(out), "--fit-order", "3", "--quiet"]) == 0
    stats, shear = Table.read(out / "stats.ecsv"), Table.read(out / "shear.ecsv")
    assert list(stats["sample"]).count("stars S") == 2 and "large galaxies" in set(stats["sample"])
    assert list(shear["chip"]) == [1] and stats.meta["params"]["chips"] == [1]
    assert stats.meta["params"]["distortion"] == "none"


def test_a_cluster_run_measures_with_the_camera(camera_dataset, result):
    """The per-pointing tasks on a dask cluster get the data set's camera (its
    chip centre for rotated ellipticities, no camera distortion), not WFPC2:
    the same tables as the serial run, bit for bit."""
    pytest.importorskip("distributed")
    from ksbcore.distributed import PointingMapper, connect

    with connect(workers=1, say=lambda message: None) as client:
        cluster = Pipeline(camera_dataset, pointing_map=PointingMapper(client, progress=False)).run(PARAMS)
    for name in ("galaxies", "shear", "stats"):
        serial, distributed = getattr(result, name), getattr(cluster, name)
        assert serial.colnames == distributed.colnames, name
        for column in serial.colnames:
            a, b = np.asarray(serial[column]), np.asarray(distributed[column])
            same = np.array_equal(a, b, equal_nan=True) if a.dtype.kind == "f" else np.array_equal(a, b)
            assert same, (name, column)
