"""Tests of ksbcore.wfpc2 against the paper's and the reference notes' facts.

Facts (``reference/wfpc2/README.md`` and rrg2000 section "Camera Distortion"):
the camera-distortion pattern is radial, <e1r> = 0.007 (+- 0.001) on each WF
chip, cross-checked at 0.0072-0.0077 for every solution, |<e2r>|, |<e1>|,
|<e2>| < 0.001, |e| ~ 0.022 at the corners and 0.011 mid-edge, corner
displacements of 4-5 px.
"""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from ksbcore import wfpc2
from ksbcore.errors import DataError
from ksbcore.shapes import rotate_ellipticity

SOLUTIONS = wfpc2.SOLUTIONS
CORNERS = (np.array([0.0, 799.0, 0.0, 799.0]), np.array([0.0, 0.0, 799.0, 799.0]))
MID_EDGES = (np.array([399.5, 399.5, 0.0, 799.0]), np.array([0.0, 799.0, 399.5, 399.5]))


@pytest.fixture
def rng():
    return np.random.default_rng(20000)


@pytest.fixture(scope="module")
def grid():
    # every 4th pixel: the chip mean converges to 1e-6 well before this
    return wfpc2.chip_grid(4)


def _chip_means(chip, grid, **kw):
    x, y = grid
    e1, e2 = wfpc2.distortion_ellipticity(chip, x, y, **kw)
    e1r, e2r = rotate_ellipticity(e1, e2, x, y)
    return e1r.mean(), e2r.mean(), e1.mean(), e2.mean()


@pytest.mark.parametrize("chip", wfpc2.WF_CHIPS)
def test_default_solution_reproduces_paper_table(chip, grid):
    e1r, e2r, e1, e2 = _chip_means(chip, grid)
    assert abs(e1r - 0.007) <= 0.001, f"chip {chip}: <e1r> = {e1r:.5f}, paper 0.007 +- 0.001"
    for name, val in (("e2r", e2r), ("e1", e1), ("e2", e2)):
        assert abs(val) < 0.001, f"chip {chip}: |<{name}>| = {abs(val):.2e}, paper < 0.001"


@pytest.mark.parametrize("solution", SOLUTIONS)
@pytest.mark.parametrize("chip", wfpc2.WF_CHIPS)
def test_every_solution_in_cross_check_range(solution, chip, grid):
    # README: 0.0072-0.0077, quoted to 2 significant figures
    e1r, e2r, e1, e2 = _chip_means(chip, grid, solution=solution)
    assert 0.00715 <= e1r <= 0.00775, f"{solution} chip {chip}: <e1r> = {e1r:.5f}"
    assert max(abs(e2r), abs(e1), abs(e2)) < 0.001, (
        f"{solution} chip {chip}: <e2r>={e2r:.2e} <e1>={e1:.2e} <e2>={e2:.2e}")


@pytest.mark.parametrize("solution", SOLUTIONS)
@pytest.mark.parametrize("chip", wfpc2.WF_CHIPS)
def test_corner_and_mid_edge_amplitude(solution, chip):
    e1, e2 = wfpc2.distortion_ellipticity(chip, *CORNERS, solution=solution)
    corner = np.hypot(e1, e2)
    assert np.all((corner > 0.020) & (corner < 0.025)), f"{solution} chip {chip}: corner |e| = {corner}"
    e1, e2 = wfpc2.distortion_ellipticity(chip, *MID_EDGES, solution=solution)
    mid = np.hypot(e1, e2)
    assert np.all((mid > 0.0095) & (mid < 0.0125)), f"{solution} chip {chip}: mid-edge |e| = {mid}"


@pytest.mark.parametrize("solution", SOLUTIONS)
@pytest.mark.parametrize("chip", wfpc2.WF_CHIPS)
def test_corner_displacement(solution, chip):
    # "corner displacements of 4-5 px": each axis component of true - observed
    # after the centre-linear part is removed (the vector is ~sqrt(2) larger)
    xo, yo = CORNERS
    xt, yt = wfpc2.corrected_position(chip, xo, yo, solution=solution)
    comp = np.abs(np.concatenate([xt - xo, yt - yo]))
    assert np.all((comp > 3.7) & (comp < 5.0)), f"{solution} chip {chip}: |dx|, |dy| = {comp}"
    # pincushion: the true position is nearer the centre than the observed one
    r_obs = np.hypot(xo - 399.5, yo - 399.5)
    r_true = np.hypot(xt - 399.5, yt - 399.5)
    assert np.all(r_true < r_obs), f"{solution} chip {chip}: r_true {r_true} vs r_obs {r_obs}"


@pytest.mark.parametrize("solution", SOLUTIONS)
@pytest.mark.parametrize("chip", wfpc2.CHIPS)
def test_radial_by_paper_test(solution, chip):
    # eq:ephi_radial: df/dr - f/r > 0 (radial) everywhere away from the centre
    x, y = wfpc2.chip_grid(25)
    keep = np.hypot(x - 399.5, y - 399.5) > 50
    res = wfpc2.radial_test(chip, x[keep], y[keep], solution=solution)
    frac = np.mean(res["radial"] > 0)
    assert frac == 1.0, f"{solution} chip {chip}: radial at {frac:.3f} of the grid"


@pytest.mark.parametrize("solution", SOLUTIONS)
@pytest.mark.parametrize("chip", wfpc2.CHIPS)
def test_phi_vanishes_at_centre(solution, chip):
    phi = wfpc2.distortion_matrix(chip, 399.5, 399.5, solution=solution)
    assert_allclose(phi, 0.0, rtol=0, atol=1e-12, err_msg=f"{solution} chip {chip}")
    xt, yt = wfpc2.corrected_position(chip, 399.5, 399.5, solution=solution)
    assert_allclose([xt[0], yt[0]], [399.5, 399.5], rtol=0, atol=1e-9)


@pytest.mark.parametrize("solution", SOLUTIONS)
@pytest.mark.parametrize("chip", wfpc2.CHIPS)
def test_analytic_derivative_equals_finite_difference(solution, chip, rng):
    x, y = rng.uniform(0, 799, (2, 200))
    h = 0.1  # px; a cubic's central-difference error is c h^2 < 5e-10
    phi = wfpc2.distortion_matrix(chip, x, y, solution=solution)
    fd = np.empty_like(phi)
    for j, (dx, dy) in enumerate(((h, 0.0), (0.0, h))):
        xp, yp = wfpc2.corrected_position(chip, x + dx, y + dy, solution=solution)
        xm, ym = wfpc2.corrected_position(chip, x - dx, y - dy, solution=solution)
        fd[:, 0, j] = (xp - xm) / (2 * h)
        fd[:, 1, j] = (yp - ym) / (2 * h)
    # phi = I - dx/dx'
    assert_allclose(phi, np.eye(2) - fd, rtol=0, atol=2e-9, err_msg=f"{solution} chip {chip}")


@pytest.mark.parametrize("solution", SOLUTIONS)
@pytest.mark.parametrize("chip", wfpc2.CHIPS)
def test_observed_position_inverts_corrected_position(solution, chip, rng):
    xt, yt = rng.uniform(-20, 820, (2, 500))
    xo, yo = wfpc2.observed_position(chip, xt, yt, solution=solution)
    xb, yb = wfpc2.corrected_position(chip, xo, yo, solution=solution)
    err = max(np.abs(xb - xt).max(), np.abs(yb - yt).max())
    assert err < 1e-6, f"{solution} chip {chip}: round trip error {err:.2e} px"
    # and the other way round
    xt2, yt2 = wfpc2.corrected_position(chip, xt, yt, solution=solution)
    xo2, yo2 = wfpc2.observed_position(chip, xt2, yt2, solution=solution)
    err = max(np.abs(xo2 - xt).max(), np.abs(yo2 - yt).max())
    assert err < 1e-6, f"{solution} chip {chip}: inverse round trip error {err:.2e} px"


def _resampled_round_gaussian(chip, x0, y0, sigma, half, solution):
    """A round Gaussian of width ``sigma`` in the *true* frame, observed on the
    raw pixel grid around ``(x0, y0)`` (eq:i: i'(x') = i(x(x'))); its
    unweighted moments about the centroid, and the ellipticity (eq:epsilon_def)."""
    axis = np.arange(-half, half + 1.0)
    dy, dx = np.meshgrid(axis, axis, indexing="ij")
    xo, yo = x0 + dx, y0 + dy
    xt, yt = wfpc2.corrected_position(chip, xo.ravel(), yo.ravel(), solution=solution)
    xc, yc = wfpc2.corrected_position(chip, x0, y0, solution=solution)
    img = np.exp(-((xt - xc) ** 2 + (yt - yc) ** 2) / (2 * sigma**2))
    xo, yo = xo.ravel(), yo.ravel()
    mx, my = np.sum(img * xo) / img.sum(), np.sum(img * yo) / img.sum()
    q11 = np.sum(img * (xo - mx) ** 2) / img.sum()
    q22 = np.sum(img * (yo - my) ** 2) / img.sum()
    q12 = np.sum(img * (xo - mx) * (yo - my)) / img.sum()
    return (q11 - q22) / (q11 + q22), 2 * q12 / (q11 + q22)


@pytest.mark.parametrize("solution", ["trauger", "cubic"])
@pytest.mark.parametrize("where", [(760.0, 760.0), (40.0, 700.0), (399.5, 20.0)])
def test_sign_convention_with_resampled_image(solution, where):
    # a round source pushed through the mapping gets e = 2 gamma (eq:epsilon_phi)
    # with the sign distortion_ellipticity gives; differences are O(phi^2) ~ 5e-4
    chip = 2
    e1, e2 = _resampled_round_gaussian(chip, *where, sigma=3.0, half=24, solution=solution)
    p1, p2 = wfpc2.distortion_ellipticity(chip, *where, solution=solution)
    assert_allclose([e1, e2], [p1[0], p2[0]], rtol=0, atol=5e-4,
                    err_msg=f"measured e {e1:.5f},{e2:.5f} vs 2 gamma {p1[0]:.5f},{p2[0]:.5f}")
    er1, _ = rotate_ellipticity(e1, e2, *where)
    assert er1 > 0.005, f"resampled round source at {where} is not radial: e1r = {er1:.5f}"


def test_exact_and_first_order_phi_agree():
    x, y = CORNERS
    a = wfpc2.distortion_matrix(3, x, y)
    b = wfpc2.distortion_matrix(3, x, y, exact=True)
    # they differ by phi^2, phi ~ 0.02 at the corners
    assert_allclose(a, b, rtol=0, atol=1e-3)
    assert np.abs(a - b).max() > 1e-6


def test_trauger_linear_terms():
    # A + B (n - 1.5) + C (n - 1.5)^2 at n = 1.37506 (800 nm), wf2-trauger.txt
    dn = 1.3750561 - 1.5
    scale = 9.913114e-1 - 6.963298e-2 * dn + 1.496512e-2 * dn**2
    skew = 2.521394e-4 - 4.729279e-5 * dn + 5.016880e-5 * dn**2
    L = wfpc2.linear_part(2, "trauger", 800.0)
    assert_allclose(L, [[scale, skew], [skew, scale]], rtol=0, atol=1e-8)  # dn to 1e-7
    assert abs(scale - 1.0) < 3e-4 and abs(skew) < 3e-4, f"scale {scale}, skew {skew}"
    # keeping that skew ("similarity") gives a uniform e2 = -2 skew / scale everywhere
    _, e2 = wfpc2.distortion_ellipticity(2, 399.5, 399.5, linear="similarity")
    assert_allclose(e2, -2 * skew / scale, rtol=1e-6)


def test_mgf2_index():
    # ordinary index of MgF2 at 0.8 um is 1.3751 (e.g. Dodge 1984, Appl. Opt. 23, 1980)
    assert abs(wfpc2.mgf2_index(800.0) - 1.3751) < 3e-4
    # normal dispersion: larger index at shorter wavelength
    assert wfpc2.mgf2_index(550.0) > wfpc2.mgf2_index(800.0)


def test_wavelength_changes_trauger_little(grid):
    a, *_ = _chip_means(3, grid, wavelength_nm=800.0)
    b, *_ = _chip_means(3, grid, wavelength_nm=555.0)
    assert a != b and abs(a - b) < 5e-4, f"<e1r> {a:.5f} (800 nm) vs {b:.5f} (555 nm)"


def test_chip_array_matches_scalar_calls(rng):
    chip = rng.integers(1, 5, 300)
    x, y = rng.uniform(0, 799, (2, 300))
    phi = wfpc2.distortion_matrix(chip, x, y)
    for c in wfpc2.CHIPS:
        sel = chip == c
        assert_allclose(phi[sel], wfpc2.distortion_matrix(c, x[sel], y[sel]), rtol=0, atol=0)


def test_nonfinite_positions_give_nan():
    phi = wfpc2.distortion_matrix(2, [np.nan, 100.0], [1.0, 100.0])
    assert np.all(np.isnan(phi[0])) and np.all(np.isfinite(phi[1]))
    xo, yo = wfpc2.observed_position(2, [np.nan, 100.0], [1.0, 100.0])
    assert np.isnan(xo[0]) and np.isfinite(xo[1])


@pytest.mark.parametrize("bad", [0, 5, "WF2"])
def test_bad_chip_raises(bad):
    with pytest.raises(DataError, match="chip"):
        wfpc2.distortion_matrix(bad, [1.0], [1.0])


def test_bad_solution_raises():
    with pytest.raises(DataError, match="solution"):
        wfpc2.distortion_matrix(2, [1.0], [1.0], solution="holtzman")


def test_chip_grid_symmetric():
    x, y = wfpc2.chip_grid(50)
    assert x.size == 256 and x.min() == 24.5 and x.max() == 774.5
    assert_allclose([x.mean(), y.mean()], [399.5, 399.5], rtol=0, atol=1e-12)
    x, y = wfpc2.chip_grid(1)
    assert x.size == 800 * 800 and x.min() == 0 and x.max() == 799


def test_vignetted_strip():
    v = wfpc2.vignetted([10.0, 400.0, 400.0, 49.0, 50.0], [400.0, 10.0, 400.0, 400.0, 50.0])
    assert v.tolist() == [True, True, False, True, False]


def test_offtab_and_anderson_king_angles_agree():
    # two independent sources: OFFTAB THETA differences from WF3 are A&K's chip rotations
    theta3 = wfpc2.chip_reference(3)[0]
    for chip in wfpc2.CHIPS:
        diff = (wfpc2.chip_reference(chip)[0] - theta3) % 360
        ak = wfpc2.ANDERSON_KING_GLOBAL["theta_deg"][chip]
        assert abs(diff - ak) < 0.02, f"chip {chip}: OFFTAB {diff:.3f} vs A&K {ak:.3f} deg"
        # the plot frame is the A&K frame turned by 180 deg, rounded to quarter turns
        mos = (wfpc2.mosaic_angle_deg(chip) - 180) % 360
        assert abs(mos - ak) < 0.6


def test_chevron_layout():
    # fig:wf_shear: WF2 upper left, WF3 lower left, WF4 lower right, PC1 upper right
    quadrant = {1: (1, 1), 2: (-1, 1), 3: (-1, -1), 4: (1, -1)}
    for chip, (sx, sy) in quadrant.items():
        X, Y = wfpc2.chip_to_mosaic(chip, *wfpc2.chip_grid(100))
        assert np.all(np.sign(X) == sx) and np.all(np.sign(Y) == sy), f"chip {chip}"
        # the (0, 0) corner is the one nearest the apex
        ox, oy = wfpc2.mosaic_offset(chip)
        assert np.hypot(ox, oy) <= np.hypot(X, Y).min() + 1e-9
        # the physical placement (A&K, WF3 frame turned by 180 deg) agrees to ~100 px
        Xp, Yp = wfpc2.chip_to_wf3_frame(chip, *wfpc2.chip_grid(100))
        sep = np.hypot(-Xp - X, -Yp - Y)
        assert sep.max() < 150, f"chip {chip}: plot vs physical placement differ by {sep.max():.0f} px"
    # neighbours are quarter turns apart
    angles = [wfpc2.mosaic_angle_deg(c) for c in (3, 4, 1, 2)]
    assert np.all(np.diff(angles) % 360 == 90)


def test_plate_scales():
    for chip in wfpc2.WF_CHIPS:
        assert abs(wfpc2.PLATE_SCALE_ARCSEC[chip] - wfpc2.WF_PLATE_SCALE_ARCSEC) < 1e-4
    assert abs(wfpc2.PLATE_SCALE_ARCSEC[1] - wfpc2.PC_PLATE_SCALE_ARCSEC) < 1e-4
    # A&K PC/WF3 scale ratio is the IDCTAB one to 0.5 %
    ratio = wfpc2.PLATE_SCALE_ARCSEC[1] / wfpc2.PLATE_SCALE_ARCSEC[3]
    assert abs(ratio / wfpc2.ANDERSON_KING_GLOBAL["alphak"][1] - 1) < 5e-3


def test_position_jacobian_is_identity_minus_phi(rng):
    x, y = rng.uniform(0, 799, (2, 50))
    M = wfpc2.position_jacobian(4, x, y, solution="anderson_king")
    phi = wfpc2.distortion_matrix(4, x, y, solution="anderson_king")
    assert_allclose(M, np.eye(2) - phi, rtol=0, atol=1e-15)
    exact = wfpc2.distortion_matrix(4, x, y, solution="anderson_king", exact=True)
    assert_allclose(np.linalg.inv(M), np.eye(2) + exact, rtol=0, atol=1e-12)
