"""ksbcore.io: images, catalogues and data sets read as users have them, and
every bad file gives a one-line DataError naming the file."""

import os

import astropy
import numpy as np
import pytest
from astropy.io import fits
from astropy.table import Table

from ksbcore import io
from ksbcore.errors import DataError

# A real archival WFPC2 exposure shipped with astropy (U2EQ0201T, F673N), cut to 40 x 40 per chip.


@pytest.fixture
def rng():
    return np.random.default_rng(20001)


ARCHIVAL = os.path.join(os.path.dirname(astropy.__file__), "io", "fits", "tests", "data", "test0.fits")


def test_reads_archival_wfpc2_multi_extension_file():
    images = io.read_chip_images(ARCHIVAL)
    assert sorted(images) == [1, 2, 3, 4]
    with fits.open(ARCHIVAL) as hdul:
        for hdu in hdul[1:]:
            chip = hdu.header["DETECTOR"]
            np.testing.assert_array_equal(images[chip].data, hdu.data.astype(float))
    assert images[2].data.dtype == np.float64 and images[2].shape == (40, 40)


@pytest.mark.parametrize("compress", [False, True])
def test_chip_images_round_trip(tmp_path, compress, rng):
    data = {2: rng.normal(100, 5, (30, 40)), 4: rng.normal(50, 5, (30, 40))}
    path = tmp_path / "img.fits"
    io.write_chip_images(path, data, header={"SIMUL": True}, compress=compress)
    back = io.read_chip_images(path)
    assert sorted(back) == [2, 4]
    # float32 storage, and for compression quantisation of sigma / q with q = 64
    tol = 5 / io.COMPRESSION_QUANTIZE_LEVEL if compress else 1e-4
    for chip in data:
        assert np.max(np.abs(back[chip].data - data[chip])) < tol


@pytest.mark.parametrize("compress", [False, True])
def test_dtype_none_keeps_the_files_float32(tmp_path, compress, rng):
    """``dtype=None`` keeps float32 pixels (what a long-lived server caches), in native byte
    order and exactly the float64 read's values; other pixel types still come as float64."""
    path = tmp_path / "img.fits"
    io.write_chip_images(path, {2: rng.normal(100, 5, (30, 40))}, compress=compress)
    wide, kept = io.read_chip_images(path)[2].data, io.read_chip_images(path, dtype=None)[2].data
    assert wide.dtype == np.float64 and kept.dtype == np.float32 and kept.dtype.isnative
    np.testing.assert_array_equal(kept.astype(np.float64), wide)
    ints = tmp_path / "int.fits"
    fits.PrimaryHDU(np.arange(12, dtype=np.int16).reshape(3, 4)).writeto(ints)
    assert io.read_chip_images(ints, chip=3, dtype=None)[3].data.dtype == np.float64


def test_single_chip_file_takes_chip_from_argument(tmp_path):
    path = tmp_path / "one.fits"
    fits.PrimaryHDU(np.zeros((5, 5))).writeto(path)
    assert list(io.read_chip_images(path, chip=3)) == [3]
    with pytest.raises(DataError, match="DETECTOR"):
        io.read_chip_images(path)


@pytest.mark.parametrize("content, match", [
    (None, "file not found"),
    (b"this is not FITS" * 200, "not a readable FITS file"),
])
def test_bad_image_files(tmp_path, content, match):
    path = tmp_path / "bad.fits"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(DataError, match=match) as info:
        io.read_chip_images(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_repeated_chip_is_an_error(tmp_path):
    path = tmp_path / "dup.fits"
    hdus = [fits.PrimaryHDU()] + [fits.ImageHDU(np.zeros((4, 4)), name="SCI") for _ in range(2)]
    for hdu in hdus[1:]:
        hdu.header["DETECTOR"] = 2
    fits.HDUList(hdus).writeto(path)
    with pytest.raises(DataError, match="chip 2 appears twice"):
        io.read_chip_images(path)


def _write(table, path):
    io.write_table(table, path)
    return path


@pytest.mark.parametrize("suffix", [".ecsv", ".fits"])
def test_catalogue_round_trip_and_one_based(tmp_path, suffix):
    table = Table({"x": [1.0, 10.5], "y": [2.0, 20.0], "chip": [2, 3], "area": [12, 30]})
    path = _write(table, tmp_path / f"cat{suffix}")
    cat = io.read_catalogue(path)
    np.testing.assert_array_equal(cat["x"], [1.0, 10.5])
    one = io.read_catalogue(path, one_based=True)
    np.testing.assert_array_equal(one["x"], [0.0, 9.5])
    np.testing.assert_array_equal(one["y"], [1.0, 19.0])
    assert one.meta["converted_from_one_based"]


@pytest.mark.parametrize("table, match", [
    (Table({"x": [1.0]}), r"missing column\(s\) y"),
    (Table({"x": ["a"], "y": [1.0]}), "column x is"),
    (Table({"x": [1.0, np.nan], "y": [1.0, 2.0]}), "1 non-finite x position"),
    (Table({"x": [1.0], "y": [1.0], "chip": [2.5]}), "integer chip"),
])
def test_bad_catalogues(tmp_path, table, match):
    path = _write(table, tmp_path / "cat.ecsv")
    with pytest.raises(DataError, match=match) as info:
        io.read_catalogue(path)
    assert str(path) in str(info.value)


def test_corrupt_catalogue(tmp_path):
    path = tmp_path / "cat.ecsv"
    path.write_text("# %ECSV 1.0\n# ---\n# garbage: [\n")
    with pytest.raises(DataError, match="not a readable"):
        io.read_catalogue(path)


def test_positions_off_the_image(tmp_path):
    images = {2: np.zeros((50, 40))}
    inside = Table({"x": [-0.5, 39.5], "y": [0.0, 49.5], "chip": [2, 2]})
    io.check_on_image(inside, images, "cat")
    with pytest.raises(DataError, match=r"1 position\(s\) off chip 2 .*row 1"):
        io.check_on_image(Table({"x": [1.0, 40.0], "y": [1.0, 1.0], "chip": [2, 2]}), images, "cat")
    with pytest.raises(DataError, match=r"chip\(s\) \[3\] not in the image"):
        io.check_on_image(Table({"x": [1.0], "y": [1.0], "chip": [3]}), images, "cat")


def test_dataset_manifest_round_trip(tmp_path):
    io.write_chip_images(tmp_path / "s.fits", {2: np.zeros((8, 8))})
    _write(Table({"x": [1.0], "y": [1.0], "chip": [2]}), tmp_path / "s.ecsv")
    io.write_manifest(tmp_path, {"name": 'odd "name"', "simulated": True, "fields": [
        {"name": "M4", "kind": "stars", "image": "s.fits", "catalogue": "s.ecsv", "focus_um": -1.5}]})
    ds = io.load_dataset(tmp_path)
    assert ds.name == 'odd "name"' and ds.simulated and ds.truth is None
    (field,) = ds.of_kind("stars")
    assert field.meta == {"focus_um": -1.5}
    assert list(field.read_images()) == [2] and len(field.read_catalogue()) == 1


@pytest.mark.parametrize("manifest, match", [
    (None, "no dataset.toml"),
    ("name = [", "invalid TOML"),
    ("name = 'x'\n", r"no \[\[fields\]\]"),
    ("[[fields]]\nname='a'\nkind='stars'\nimage='s.fits'\n", "lacks catalogue"),
    ("[[fields]]\nname='a'\nkind='qso'\nimage='s.fits'\ncatalogue='s.ecsv'\n", "kind 'qso'"),
    ("[[fields]]\nname='a'\nkind='stars'\nimage='gone.fits'\ncatalogue='s.ecsv'\n", "image .*gone.fits not found"),
])
def test_bad_datasets(tmp_path, manifest, match):
    if manifest is not None:
        (tmp_path / "dataset.toml").write_text(manifest)
    with pytest.raises(DataError, match=match):
        io.load_dataset(tmp_path)


def test_missing_data_directory(tmp_path):
    with pytest.raises(DataError, match="data directory not found"):
        io.load_dataset(tmp_path / "nowhere")
