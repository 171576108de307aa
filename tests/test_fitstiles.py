"""ksbcore.fitstiles: ksbcore's row-tiled Rice images decoded bitwise as astropy decodes them,
and every other layout left to astropy."""

import glob

import numpy as np
import pytest
from astropy.io import fits

import ksbcore
from ksbcore import io
from ksbcore.errors import DataError
from ksbcore.fitstiles import decompress_rows

SAMPLE_IMAGES = sorted(glob.glob(str(ksbcore.sample_data_path() / "**" / "*.fits"), recursive=True))


def _bits(a):
    return np.ascontiguousarray(a, dtype=np.float32).view(np.uint32)


def _compare_file(path):
    """(images decoded fast, images) after checking each equals astropy's bitwise."""
    fast = 0
    with fits.open(path, memmap=False) as ours, fits.open(path, memmap=False) as theirs:
        for mine, ref in zip(ours, theirs):
            if not mine.is_image:
                continue
            got, want = decompress_rows(mine), ref.data
            if got is not None:
                fast += 1
                assert got.dtype == want.dtype == np.float32
                np.testing.assert_array_equal(_bits(got), _bits(want))
    return fast


@pytest.mark.parametrize("path", SAMPLE_IMAGES, ids=lambda p: p.split("sample_data")[-1])
def test_every_sample_image_decodes_bitwise_as_astropy(path):
    with fits.open(path) as hdul:
        n_images = sum(h.is_image and h.header.get("NAXIS", 0) == 2 for h in hdul)
    assert _compare_file(path) == n_images > 0  # every chip took the fast path


def test_fresh_file_with_constant_rows_and_a_star(tmp_path):
    # constant rows do not quantise and are stored losslessly (GZIP_COMPRESSED_DATA)
    rng = np.random.default_rng(5)
    noisy = rng.normal(100.0, 3.0, (64, 50))
    noisy[10:14] = 0.0
    noisy[30, 20] = 1e6
    path = tmp_path / "chips.fits"
    io.write_chip_images(path, {2: noisy, 3: np.zeros((64, 50)), 4: rng.normal(0, 1e-3, (64, 50))}, compress=True)
    with fits.open(path, disable_image_compression=True) as raw:
        assert sum(len(tile) > 0 for tile in raw[1].data["GZIP_COMPRESSED_DATA"]) == 4
    assert _compare_file(path) == 3
    images = io.read_chip_images(path)
    with fits.open(path) as hdul:
        for hdu in hdul[1:]:
            np.testing.assert_array_equal(images[hdu.header["DETECTOR"]].data, hdu.data.astype(float))


def test_other_layouts_go_to_astropy(tmp_path):
    rng = np.random.default_rng(6)
    data = rng.normal(10.0, 1.0, (40, 30)).astype(np.float32)
    with_nan = data.copy()
    with_nan[3, 4] = np.nan
    hdus = [fits.PrimaryHDU(),
            fits.ImageHDU(data),                                                    # not compressed
            fits.CompImageHDU(data, compression_type="GZIP_2"),                     # another algorithm
            fits.CompImageHDU(data, compression_type="RICE_1", tile_shape=(8, 30)),  # tiles of 8 rows
            fits.CompImageHDU(data, compression_type="RICE_1", quantize_method=1),  # dither 1
            fits.CompImageHDU(with_nan, compression_type="RICE_1", quantize_method=2),  # blank pixels
            fits.CompImageHDU(data.astype(np.float64), compression_type="RICE_1", quantize_method=2)]  # 64-bit
    path = tmp_path / "others.fits"
    fits.HDUList(hdus).writeto(path)
    with fits.open(path) as hdul:
        taken = [decompress_rows(h) is not None for h in hdul[1:]]
    assert taken == [False] * 6
    _compare_file(path)


def test_decoded_once_already_loaded_data_is_left_alone(tmp_path):
    path = tmp_path / "c.fits"
    io.write_chip_images(path, {2: np.random.default_rng(1).normal(0, 1, (20, 20))}, compress=True)
    with fits.open(path) as hdul:
        hdul[1].data  # noqa: B018 - astropy decodes it: the HDU keeps that array
        assert decompress_rows(hdul[1]) is None


@pytest.mark.parametrize("keep", [0.5, 0.9, 0.99])  # 0.999 cuts only padding
def test_truncated_compressed_file_is_one_error(tmp_path, keep):
    path = tmp_path / "c.fits"
    io.write_chip_images(path, {2: np.random.default_rng(2).normal(0, 1, (200, 200))}, compress=True)
    raw = path.read_bytes()
    cut = tmp_path / "cut.fits"
    cut.write_bytes(raw[: int(len(raw) * keep)])
    with pytest.raises(DataError, match="cut.fits"):
        io.read_chip_images(cut)
