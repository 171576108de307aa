"""The ksbcore command line: output tables, and bad input as one line and a
non-zero exit status, never a traceback."""

import numpy as np
import pytest
from astropy.table import Table

from ksbcore import io
from ksbcore.cli import main


def gaussian_image(shape, positions, sigma2, flux=5000.0):
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    image = np.zeros(shape)
    for x, y in positions:
        image += flux / (2 * np.pi * sigma2) * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma2))
    return image


@pytest.fixture
def exposure(tmp_path):
    positions = {2: [(30.3, 40.6), (70.0, 20.2)], 3: [(50.5, 50.5)]}
    images = {chip: gaussian_image((100, 100), pos, 2.0) for chip, pos in positions.items()}
    io.write_chip_images(tmp_path / "exp.fits", images)
    rows = [(x, y, chip) for chip, pos in positions.items() for x, y in pos]
    # Catalogue order interleaves chips: the output must keep it.
    rows = [rows[2], rows[0], rows[1]]
    table = Table(rows=rows, names=("x", "y", "chip"))
    table["area"] = [20.0, 30.0, 40.0]
    io.write_table(table, tmp_path / "cat.ecsv")
    return tmp_path, table


def test_measure_writes_one_row_per_object_in_order(exposure, capsys):
    path, catalogue = exposure
    status = main(["measure", str(path / "exp.fits"), str(path / "cat.ecsv"), "-o", str(path / "out.ecsv"),
                   "--noise", "1.0"])
    assert status == 0, capsys.readouterr().err
    out = Table.read(path / "out.ecsv")
    assert list(out["chip"]) == list(catalogue["chip"])
    np.testing.assert_allclose(out["x"], catalogue["x"], atol=1e-4)
    np.testing.assert_allclose(out["y"], catalogue["y"], atol=1e-4)
    # Round Gaussian of variance 2 weighted by omega = 2: J = (1/2 + 1/4)^-1 = 4/3 on each axis.
    np.testing.assert_allclose(out["j11"], 4 / 3, rtol=1e-5)
    np.testing.assert_allclose(out["e1"], 0, atol=1e-6)
    assert np.all(out["flags"] == 0) and "e1_err" in out.colnames


def test_measure_omega_from_area(exposure):
    path, catalogue = exposure
    assert main(["measure", str(path / "exp.fits"), str(path / "cat.ecsv"), "-o", str(path / "o.fits"),
                 "--omega-from-area"]) == 0
    out = Table.read(path / "o.fits")
    np.testing.assert_allclose(out["omega"], np.maximum(2.0, np.sqrt(catalogue["area"] / np.pi)))


@pytest.mark.parametrize("case, message", [
    ("missing_image", "file not found"),
    ("corrupt_image", "not a readable FITS file"),
    ("missing_column", r"missing column\(s\) y"),
    ("off_chip", "off chip 2"),
    ("unknown_chip", r"chip\(s\) \[4\] not in the image"),
    ("nan_position", "non-finite x"),
])
def test_measure_bad_input_is_one_line(exposure, capsys, case, message):
    path, catalogue = exposure
    image, cat = path / "exp.fits", path / "bad.ecsv"
    table = catalogue.copy()
    if case == "missing_image":
        image = path / "nope.fits"
    elif case == "corrupt_image":
        image = path / "corrupt.fits"
        image.write_bytes(b"\x00garbage" * 500)
    elif case == "missing_column":
        table.remove_column("y")
    elif case == "off_chip":
        table["x"][1] = 150.0
    elif case == "unknown_chip":
        table["chip"][0] = 4
    elif case == "nan_position":
        table["x"][0] = np.nan
    io.write_table(table, cat)
    status = main(["measure", str(image), str(cat), "-o", str(path / "out.ecsv")])
    err = capsys.readouterr().err
    assert status == 2
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("ksbcore measure: error:") and __import__("re").search(message, err), err


def test_help_for_every_command(capsys):
    for command in ("measure", "run", "simulate"):
        with pytest.raises(SystemExit) as info:
            main([command, "--help"])
        assert info.value.code == 0
        assert "usage: ksbcore " + command in capsys.readouterr().out


def test_run_writes_the_products_and_a_summary(tiny_dataset, tmp_path, capsys):
    from astropy.table import Table

    from ksbcore.shear import compare_to_truth

    out = tmp_path / "out"
    assert main(["run", "--data", str(tiny_dataset), "--out", str(out), "--quiet"]) == 0
    for name in ("galaxies.fits", "stars.fits", "psf_model.ecsv", "stats.ecsv", "shear.ecsv"):
        assert (out / name).is_file(), name
    printed = capsys.readouterr().out
    stars = Table.read(out / "stars.fits")
    stars.convert_bytestring_to_unicode()
    for field in np.unique(np.asarray(stars["field"])):
        mine = stars[np.asarray(stars["field"]) == field]
        assert f"stars {field}: {int(np.sum(mine['selected']))} of {len(mine)} selected" in printed, printed
    fit = compare_to_truth(Table.read(out / "shear.ecsv"))
    assert f"chi2 {fit['chi2']:.1f} for {fit['dof']} dof, m = {fit['m']:+.3f}" in printed, printed


def test_warnings_reach_the_user_as_one_line_each(exposure, capsys):
    from astropy.io import fits

    path, _ = exposure
    # a FITS catalogue whose column unit astropy does not know: astropy warns (UnitsWarning)
    cols = [fits.Column(name="x", format="D", array=np.array([32.0]), unit="furlongs per px"),
            fits.Column(name="y", format="D", array=np.array([32.0]))]
    fits.BinTableHDU.from_columns(cols).writeto(path / "odd.fits")
    status = main(["measure", str(path / "exp.fits"), str(path / "odd.fits"), "-o", str(path / "w.ecsv")])
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert any(line.startswith("ksbcore measure: warning: UnitsWarning: ") for line in lines), err
    assert all(line.startswith("ksbcore measure: ") for line in lines), err
    assert status in (0, 2)
