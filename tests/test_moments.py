"""ksbcore.measure_moments against closed forms.

An elliptical Gaussian ``A exp(-d^T Sigma^-1 d / 2)`` sampled at pixel centres
and weighted by the normalised circular Gaussian of width omega about its
centre (eq:w_Gaussian) has the moments of a Gaussian of covariance
``S = (Sigma^-1 + omega^-2)^-1``: ``J_ij = S_ij``, ``J_ijkl = S_ij S_kl + S_ik
S_jl + S_il S_jk``, flux ``I = A sqrt(det S) / omega^2`` (eq:iij_def,
eq:jij_def).  Pixel sampling adds an error ~ exp(-2 pi^2 s^2) where s^2 is the
smallest eigenvalue of S, so the exact tests keep s^2 >= 1.3 px^2 (< 1e-9).
"""

import numpy as np
import pytest

from closed_forms import covariance, gauss_j4, weighted
from ksbcore import flags as F
from ksbcore import measure_moments
from ksbcore.errors import DataError
from ksbcore.moments import TRUNCATION_K
from ksbcore.shapes import ellipticity, rotate_spinor, rotation_matrix, spinors

QUARTIC = {"j1111": (0, 0, 0, 0), "j1112": (0, 0, 0, 1), "j1122": (0, 0, 1, 1),
           "j1222": (0, 1, 1, 1), "j2222": (1, 1, 1, 1)}


def render(shape, mu, Sigma, amp, half):
    """Sum of Gaussians ``amp exp(-d^T Sigma^-1 d / 2)`` centred on ``mu``
    (N, 2) in (x, y) order, each evaluated within ``half`` px of its centre."""
    image = np.zeros(shape)
    inv = np.linalg.inv(Sigma)
    off = np.arange(-half, half + 1)
    for k in range(len(mu)):
        ix = int(round(mu[k, 0])) + off
        iy = int(round(mu[k, 1])) + off
        dx = ix[None, :] - mu[k, 0]
        dy = iy[:, None] - mu[k, 1]
        q = inv[k, 0, 0] * dx**2 + 2 * inv[k, 0, 1] * dx * dy + inv[k, 1, 1] * dy**2
        image[iy[0]:iy[-1] + 1, ix[0]:ix[-1] + 1] += amp[k] * np.exp(-0.5 * q)
    return image


def grid_centres(n, cell, rng):
    side = int(np.ceil(np.sqrt(n)))
    k = np.arange(n)
    mu = np.stack([(k % side) * cell + cell / 2, (k // side) * cell + cell / 2], -1)
    return mu + rng.uniform(-0.5, 0.5, (n, 2)), (side * cell, side * cell)


def well_sampled_sample(rng, n, sigma=(1.0, 4.0), emax=0.5, omega=(1.5, 4.0), min_eig=1.3):
    """Random Gaussians whose weighted covariance S has eigenvalues >= min_eig."""
    out = []
    while sum(len(o[0]) for o in out) < n:
        s = rng.uniform(*sigma, 4 * n)
        e = rng.uniform(0, emax, 4 * n)
        a = rng.uniform(0, np.pi, 4 * n)
        w = rng.uniform(*omega, 4 * n)
        Sigma = covariance(s, e, a)
        keep = np.linalg.eigvalsh(weighted(Sigma, w))[:, 0] >= min_eig
        out.append((Sigma[keep], w[keep]))
    Sigma = np.concatenate([o[0] for o in out])[:n]
    w = np.concatenate([o[1] for o in out])[:n]
    return Sigma, w


def check_gaussian_moments(t, S, amp, omega, rtol):
    d2 = 0.5 * (S[:, 0, 0] + S[:, 1, 1])
    for name, (i, j) in (("j11", (0, 0)), ("j12", (0, 1)), ("j22", (1, 1))):
        err = np.abs(np.asarray(t[name]) - S[:, i, j]) / d2
        assert err.max() < rtol, f"{name}: max |J - S| / d^2 = {err.max():.3g} (tol {rtol:g})"
    S4 = gauss_j4(S)
    for name, idx in QUARTIC.items():
        err = np.abs(np.asarray(t[name]) - S4[(slice(None),) + idx]) / d2**2
        assert err.max() < rtol, f"{name}: max |J4 - closed form| / d^4 = {err.max():.3g} (tol {rtol:g})"
    flux = amp * np.sqrt(np.linalg.det(S)) / omega**2
    err = np.abs(np.asarray(t["flux"]) / flux - 1)
    assert err.max() < rtol, f"flux: max relative error {err.max():.3g} (tol {rtol:g})"


@pytest.fixture(scope="module")
def gaussians():
    rng = np.random.default_rng(11)
    n = 60
    Sigma, omega = well_sampled_sample(rng, n)
    mu, shape = grid_centres(n, 80, rng)
    amp = rng.uniform(1e3, 1e4, n)
    image = render(shape, mu, Sigma, amp, half=38)
    start = mu + rng.uniform(-0.7, 0.7, (n, 2))
    return dict(image=image, mu=mu, Sigma=Sigma, omega=omega, amp=amp, start=start)


def test_closed_form_moments_large_stamp(gaussians):
    g = gaussians
    t = measure_moments(g["image"], g["start"][:, 0], g["start"][:, 1], g["omega"],
                        stamp_radius=36, centroid_tol=1e-9)
    assert np.all(t["flags"] == 0), f"flags {np.unique(t['flags'])}"
    err = np.hypot(t["x"] - g["mu"][:, 0], t["y"] - g["mu"][:, 1])
    assert err.max() < 1e-6, f"centroid off by up to {err.max():.3g} px"
    check_gaussian_moments(t, weighted(g["Sigma"], g["omega"]), g["amp"], g["omega"], 1e-6)
    np.testing.assert_array_equal(t["x_input"], g["start"][:, 0])
    np.testing.assert_array_equal(t["omega"], g["omega"])


def test_closed_form_default_stamp_and_tolerance(gaussians):
    # Default stamp (h = ceil(5 omega)) and default centroid tolerance: a
    # Gaussian's Newton step is exact, so the centroid is still found to 1e-6.
    g = gaussians
    t = measure_moments(g["image"], g["start"][:, 0], g["start"][:, 1], g["omega"])
    assert np.all(t["flags"] == 0)
    err = np.hypot(t["x"] - g["mu"][:, 0], t["y"] - g["mu"][:, 1])
    assert err.max() < 1e-6, f"centroid off by up to {err.max():.3g} px"
    assert np.all(t["n_iter"] <= 2), f"Newton iterations {np.bincount(t['n_iter'])}"
    e1, e2 = ellipticity(weighted(g["Sigma"], g["omega"]))
    de = np.hypot(t["e1"] - e1, t["e2"] - e2)
    assert de.max() < 1e-4, f"|e - e_true| up to {de.max():.3g} at the default stamp"


def test_truncation_bias_on_e_below_1e4():
    # Sources much larger than omega fill the stamp: the case where truncating
    # at h = ceil(k omega) matters most.  Pixel sampling is exact here.
    rng = np.random.default_rng(3)
    n = 24
    Sigma = covariance(rng.uniform(6, 14, n), rng.uniform(0.5, 0.8, n), rng.uniform(0, np.pi, n))
    omega = rng.uniform(1.5, 3.5, n)
    mu, shape = grid_centres(n, 140, rng)
    image = render(shape, mu, Sigma, np.full(n, 100.0), half=68)
    # recenter=False: about the true centres, with the stamp proper and no
    # margin, the smallest stamp an object ever gets
    t = measure_moments(image, mu[:, 0], mu[:, 1], omega, recenter=False)
    assert np.all(t["flags"] == 0)
    e1, e2 = ellipticity(weighted(Sigma, omega))
    de = np.hypot(t["e1"] - e1, t["e2"] - e2)
    assert de.max() < 1e-4, f"truncation at {TRUNCATION_K} omega biases e by up to {de.max():.3g}"
    # and it is a real effect: a stamp of 3 omega is visibly biased
    small = measure_moments(image, mu[:, 0], mu[:, 1], omega, stamp_radius=int(np.ceil(3 * omega.min())),
                            recenter=False)
    assert np.hypot(small["e1"] - e1, small["e2"] - e2).max() > 1e-3


# --------------------------------------------------------------------------
# Rotations: a non-Gaussian profile (two offset Gaussians) so that nu != 0
# --------------------------------------------------------------------------

CENTRE = np.array([40.3, 39.6])
PARTS = [  # offset from CENTRE (x, y), covariance, amplitude
    (np.array([0.0, 0.0]), covariance(2.2, 0.3, 0.4), 1000.0),
    (np.array([2.5, 1.0]), covariance(1.8, 0.2, -0.7), 600.0),
]


def render_rotated(phi, shape=(80, 80)):
    """The two-Gaussian profile rotated counter-clockwise by phi about CENTRE."""
    R = rotation_matrix(phi)
    mu = np.array([CENTRE + R @ off for off, _, _ in PARTS])
    Sigma = np.array([R @ cov @ R.T for _, cov, _ in PARTS])
    return render(shape, mu, Sigma, np.array([a for _, _, a in PARTS]), half=30)


def measure_rotation(image):
    return measure_moments(image, [CENTRE[0] + 0.4], [CENTRE[1] - 0.3], 3.0, stamp_radius=30,
                           centroid_tol=1e-10)


@pytest.fixture(scope="module")
def unrotated():
    return measure_rotation(render_rotated(0.0))


@pytest.mark.parametrize("phi", [0.3, 1.0, np.pi / 2, 2.5, -2.0])
def test_rotation_turns_spinors(unrotated, phi):
    base = unrotated
    t = measure_rotation(render_rotated(phi))
    assert t["flags"][0] == 0 and base["flags"][0] == 0
    assert abs(base["nu1"][0]) + abs(base["nu2"][0]) > 1e-2, "profile must have nu != 0"
    # Rotating the image by +phi turns spin-l quantities by +l phi
    # (ksbcore.conventions): rotate_spinor(v, spin, -phi) applies R(+l phi).
    for (a, b), spin in ((("e1", "e2"), 2), (("mu1", "mu2"), 2), (("nu1", "nu2"), 4)):
        expect = rotate_spinor(base[a][0], base[b][0], spin, -phi)
        got = (t[a][0], t[b][0])
        np.testing.assert_allclose(got, expect, rtol=0, atol=1e-8,
                                   err_msg=f"{a},{b} at phi={phi}: got {got}, expected {expect}")
    for key in ("d2", "lam", "flux"):
        np.testing.assert_allclose(t[key][0], base[key][0], rtol=1e-9, err_msg=key)
    # the centroid rotates with the image
    c0 = np.array([base["x"][0], base["y"][0]]) - CENTRE
    np.testing.assert_allclose([t["x"][0], t["y"][0]], CENTRE + rotation_matrix(phi) @ c0, rtol=0, atol=1e-8)


def test_rot90_is_a_quarter_turn(unrotated):
    # np.rot90(k=-1) on image[y, x] maps (x, y) -> (N-1-y, x): +90 degrees.
    image = render_rotated(0.0)
    n = image.shape[0]
    base = measure_rotation(image)
    turned = measure_moments(np.rot90(image, k=-1), [n - 1 - CENTRE[1] + 0.4], [CENTRE[0] - 0.3], 3.0,
                             stamp_radius=30, centroid_tol=1e-10)
    np.testing.assert_allclose([turned["e1"][0], turned["e2"][0]], [-base["e1"][0], -base["e2"][0]], atol=1e-10)
    np.testing.assert_allclose([turned["mu1"][0], turned["mu2"][0]], [-base["mu1"][0], -base["mu2"][0]],
                               atol=1e-10)
    np.testing.assert_allclose([turned["nu1"][0], turned["nu2"][0]], [base["nu1"][0], base["nu2"][0]], atol=1e-10)
    np.testing.assert_allclose([turned["x"][0], turned["y"][0]], [n - 1 - base["y"][0], base["x"][0]], atol=1e-9)


def test_spinor_columns_use_this_omega(unrotated):
    from ksbcore.tensors import quad_tensor, quartic_tensor
    sp = spinors(quad_tensor(unrotated), quartic_tensor(unrotated), 3.0)
    for key, value in sp.items():
        np.testing.assert_allclose(unrotated[key], value, rtol=1e-12)


# --------------------------------------------------------------------------
# Noise
# --------------------------------------------------------------------------

NOISE_SIGMA = 1.0


@pytest.fixture(scope="module")
def noisy():
    """1600 copies of one elliptical Gaussian at S/N ~ 20 in one image."""
    rng = np.random.default_rng(7)
    side, cell = 40, 26
    Sigma = covariance(2.0, 0.3, 0.5)[None]
    omega = 2.5
    S = weighted(Sigma, omega)
    offset = np.array([0.23, -0.31])
    # S/N of the weighted flux: I / sigma_I, sigma_I^2 = sum w^2 var
    # = var / (4 pi omega^2) for the normalised weight (continuum limit).
    flux_err = NOISE_SIGMA / np.sqrt(4 * np.pi * omega**2)
    amp = 20 * flux_err * omega**2 / np.sqrt(np.linalg.det(S[0]))
    cell_img = render((cell, cell), np.array([[cell / 2 + offset[0], cell / 2 + offset[1]]]), Sigma,
                      np.array([amp]), half=12)
    pad = 8  # so that no stamp crosses the image edge
    clean = np.pad(np.tile(cell_img, (side, side)), pad)
    k = np.arange(side * side)
    mu = pad + np.stack([(k % side) * cell + cell / 2 + offset[0], (k // side) * cell + cell / 2 + offset[1]], -1)
    image = clean + rng.normal(0, NOISE_SIGMA, clean.shape)
    return dict(image=image, mu=mu, S=S[0], omega=omega, amp=amp, variance=NOISE_SIGMA**2)


def test_noise_linear_moments_unbiased(noisy):
    # About the true centre the weighted sums are linear in the pixels, hence
    # unbiased: the mean of I, I J_ij, I J_ijkl is the closed form within errors.
    g = noisy
    t = measure_moments(g["image"], g["mu"][:, 0], g["mu"][:, 1], g["omega"], variance=g["variance"],
                        recenter=False)
    assert np.all(t["flags"] == 0)
    n = len(t)
    flux = g["amp"] * np.sqrt(np.linalg.det(g["S"])) / g["omega"] ** 2
    snr = np.median(t["flux"] / t["flux_err"])
    assert 19 < snr < 21, f"S/N {snr:.2f}"
    expect = {"": 1.0, "j11": g["S"][0, 0], "j12": g["S"][0, 1], "j22": g["S"][1, 1]}
    S4 = gauss_j4(g["S"][None])[0]
    expect.update({name: S4[idx] for name, idx in QUARTIC.items()})
    for name, value in expect.items():
        sample = np.asarray(t["flux"]) * (np.asarray(t[name]) if name else 1.0)
        mean, err = sample.mean(), sample.std(ddof=1) / np.sqrt(n)
        pull = (mean - flux * value) / err
        assert abs(pull) < 4, f"I {name}: mean {mean:.5g} vs {flux * value:.5g} ({pull:.2f} sigma)"
    # the propagated flux error is the scatter
    ratio = np.std(t["flux"], ddof=1) / np.median(t["flux_err"])
    assert abs(ratio - 1) < 0.06, f"flux scatter / flux_err = {ratio:.3f}"


@pytest.mark.parametrize("as_map", [False, True])
def test_noise_pulls_of_e(noisy, as_map):
    g = noisy
    variance = np.full(g["image"].shape, g["variance"]) if as_map else g["variance"]
    start = g["mu"] + np.random.default_rng(1).normal(0, 0.3, g["mu"].shape)
    t = measure_moments(g["image"], start[:, 0], start[:, 1], g["omega"], variance=variance)
    assert np.all(t["flags"] == 0), f"flags {np.unique(t['flags'], return_counts=True)}"
    n = len(t)
    e_true = ellipticity(g["S"][None])
    for name, truth in (("e1", e_true[0][0]), ("e2", e_true[1][0])):
        pull = (np.asarray(t[name]) - truth) / np.asarray(t[name + "_err"])
        rms = np.sqrt(np.mean(pull**2))
        assert abs(rms - 1) < 0.05, f"rms pull of {name} = {rms:.3f} (N = {n}, stat. error 0.018)"
        mean = np.mean(pull)
        assert abs(mean) < 5 / np.sqrt(n) + 0.05, f"mean pull of {name} = {mean:.3f}"
    # the centroid is unbiased
    for axis, name in ((0, "x"), (1, "y")):
        d = np.asarray(t[name]) - g["mu"][:, axis]
        assert abs(d.mean()) < 5 * d.std() / np.sqrt(n), f"{name} bias {d.mean():.4f} +- {d.std() / np.sqrt(n):.4f}"


@pytest.mark.parametrize("omega", [2.5, 1.2])
def test_scalar_and_map_variance_agree(noisy, omega):
    # a uniform variance uses the continuum sums above omega = 1.5 px, pixel
    # sums below; a map always pixel sums
    g = noisy
    sub = slice(0, 50)
    x, y = g["mu"][sub, 0], g["mu"][sub, 1]
    a = measure_moments(g["image"], x, y, omega, variance=2.0)
    b = measure_moments(g["image"], x, y, omega, variance=np.full(g["image"].shape, 2.0))
    for name in ("flux_err", "e1_err", "e2_err"):
        np.testing.assert_allclose(a[name], b[name], rtol=1e-10, err_msg=name)
    assert "e1_err" not in measure_moments(g["image"], x, y, omega).colnames


# --------------------------------------------------------------------------
# Bad inputs: flags, NaN and errors
# --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def field():
    """Six round Gaussians (sigma 2 px) on a 120 x 100 image."""
    mu = np.array([[20.2, 20.7], [60.4, 30.1], [95.6, 70.3], [30.3, 75.8], [3.2, 50.4], [60.0, 97.6]])
    Sigma = np.repeat(covariance(2.0)[None], len(mu), axis=0)
    image = render((100 + 40, 120 + 40), mu + 20, Sigma, np.full(len(mu), 500.0), half=19)[20:-20, 20:-20]
    return dict(image=image, mu=mu)


def test_order_preserved_and_off_image(field):
    img, mu = field["image"], field["mu"]
    good = measure_moments(img, mu[:3, 0], mu[:3, 1], 2.0)
    x = np.array([mu[0, 0], np.nan, mu[1, 0], -3.0, mu[2, 0], 119.6, np.inf])
    y = np.array([mu[0, 1], 10.0, mu[1, 1], 10.0, mu[2, 1], 10.0, 5.0])
    t = measure_moments(img, x, y, 2.0)
    assert len(t) == 7
    np.testing.assert_array_equal(t["x_input"], x)
    assert list(t["flags"][[1, 3, 5, 6]]) == [F.OFF_IMAGE] * 4
    for row, ref in zip((0, 2, 4), range(3)):
        assert t["flags"][row] == 0
        for name in ("x", "y", "flux", "j11", "j2222", "e1"):
            np.testing.assert_allclose(t[name][row], good[name][ref], rtol=1e-12, err_msg=name)
    for name in ("x", "y", "flux", "j11", "j1111", "d2", "e1", "e2", "lam", "nu2"):
        assert np.all(np.isnan(t[name][[1, 3, 5, 6]])), name


def test_edge_objects_are_flagged_not_dropped(field):
    img, mu = field["image"], field["mu"]
    # mu[4] is 3.2 px from the first column, mu[5] 2.4 px from the last row
    t = measure_moments(img, mu[:, 0], mu[:, 1], 2.0)
    assert list(t["flags"][:4]) == [0, 0, 0, 0]
    for row in (4, 5):
        assert t["flags"][row] & F.EDGE, F.describe(t["flags"][row])
        assert t["flags"][row] & F.BAD_MOMENTS
        assert np.isfinite(t["j11"][row]) and np.isfinite(t["e1"][row])
    # a stamp larger than the whole image is edge too
    tiny = measure_moments(img[10:30, 10:30], [10.2], [10.7], 2.0)
    assert tiny["flags"][0] & F.EDGE


def test_nonfinite_pixels(field):
    img, mu = field["image"].copy(), field["mu"]
    img[21, 24] = np.nan  # inside the stamp of object 0
    img[30, 62] = np.inf  # inside the stamp of object 1
    img[0, 119] = np.nan  # far from every object
    t = measure_moments(img, mu[:4, 0], mu[:4, 1], 2.0)
    assert t["flags"][0] & F.NONFINITE and t["flags"][1] & F.NONFINITE
    assert t["flags"][2] == 0 and t["flags"][3] == 0
    # measured from the remaining pixels: as if the bad pixel were zero
    zeroed = field["image"].copy()
    zeroed[21, 24] = 0.0
    zeroed[30, 62] = 0.0
    ref = measure_moments(zeroed, mu[:2, 0], mu[:2, 1], 2.0)
    for name in ("x", "y", "flux", "j11", "j12", "j1122", "e1"):
        np.testing.assert_allclose(t[name][:2], ref[name], rtol=1e-12, err_msg=name)


def test_nonfinite_variance(field):
    img, mu = field["image"], field["mu"]
    var = np.ones(img.shape)
    var[20, 20] = np.nan
    t = measure_moments(img, mu[:2, 0], mu[:2, 1], 2.0, variance=var)
    assert t["flags"][0] & F.NONFINITE and t["flags"][1] == 0
    assert np.isnan(t["e1_err"][0]) and np.isfinite(t["e1"][0]) and np.isfinite(t["e1_err"][1])


def test_masked_pixels(field):
    img, mu = field["image"].copy(), field["mu"]
    img[19, 22] += 1e5  # a cosmic ray, masked
    mask = np.zeros(img.shape, bool)
    mask[19, 22] = True
    t = measure_moments(img, mu[:2, 0], mu[:2, 1], 2.0, mask=mask, variance=1.0)
    assert t["flags"][0] == F.MASKED and t["flags"][1] == 0
    zeroed = field["image"].copy()
    zeroed[19, 22] = 0.0
    ref = measure_moments(zeroed, mu[:1, 0], mu[:1, 1], 2.0, variance=1.0)
    for name in ("x", "flux", "j11", "j22", "j1111", "e2"):
        np.testing.assert_allclose(t[name][0], ref[name][0], rtol=1e-12, err_msg=name)
    # errors leave the masked pixel out too: smaller than the unmasked ones
    plain = measure_moments(field["image"], mu[:1, 0], mu[:1, 1], 2.0, variance=1.0)
    assert t["flux_err"][0] < plain["flux_err"][0]


def test_negative_flux(field):
    img, mu = field["image"], field["mu"]
    t = measure_moments(-img, mu[:2, 0], mu[:2, 1], 2.0)
    assert np.all(t["flags"] & F.NONPOSITIVE_FLUX)
    assert np.all(t["flux"] < 0)
    for name in ("x", "y", "j11", "j2222", "e1", "d2", "lam"):
        assert np.all(np.isnan(t[name])), name
    fixed = measure_moments(-img, mu[:1, 0], mu[:1, 1], 2.0, recenter=False)
    assert fixed["flags"][0] == F.NONPOSITIVE_FLUX and fixed["x"][0] == mu[0, 0]
    blank = measure_moments(np.zeros((50, 50)), [25.0], [25.0], 2.0)
    assert blank["flags"][0] & F.NONPOSITIVE_FLUX


def test_centroid_failures(field):
    img, mu = field["image"], field["mu"]
    # no updates allowed, started 0.6 px off: not converged
    t = measure_moments(img, [mu[0, 0] + 0.6], [mu[0, 1]], 2.0, max_iter=0)
    assert t["flags"][0] == F.CENTROID_NOT_CONVERGED and t["n_iter"][0] == 0
    assert np.isfinite(t["j1111"][0])  # measured about the last centre
    # started 3 px from an object with omega = 2: it moves further than omega
    t = measure_moments(img, [mu[1, 0] + 3.0], [mu[1, 1]], 2.0)
    assert t["flags"][0] & F.CENTROID_SHIFT, F.describe(t["flags"][0])
    assert abs(t["x"][0] - mu[1, 0]) < 1e-3
    # recenter=False: no iteration, moments about the input position
    t = measure_moments(img, [mu[0, 0] + 0.6], [mu[0, 1]], 2.0, recenter=False)
    assert t["flags"][0] == 0 and t["x"][0] == mu[0, 0] + 0.6 and t["n_iter"][0] == 0


def test_not_positive_definite():
    # A positive core on a negative ring: positive weighted flux, negative
    # second moments.  Measured about the true centre.
    Sigma = np.array([covariance(0.8), covariance(3.0)])
    image = render((41, 41), np.array([[20.0, 20.0], [20.0, 20.0]]), Sigma, np.array([100.0, -10.0]), half=20)
    t = measure_moments(image, [20.0], [20.0], 2.0, recenter=False)
    assert t["flux"][0] > 0 and t["j11"][0] < 0
    assert t["flags"][0] == F.NOT_POSITIVE_DEFINITE


def test_dtypes_and_empty(field):
    img, mu = field["image"], field["mu"]
    a = measure_moments(img, mu[:2, 0], mu[:2, 1], 2.0)
    b = measure_moments(img.astype(np.float32), list(mu[:2, 0]), tuple(mu[:2, 1]), np.float32(2.0))
    np.testing.assert_allclose(b["e1"], a["e1"], atol=1e-6)
    c = measure_moments(np.round(img).astype(np.int32), mu[:2, 0], mu[:2, 1], [2.0, 2.0])
    assert np.all(c["flags"] == 0)
    s = measure_moments(img, mu[0, 0], mu[0, 1], 2.0)  # scalars: one row
    assert len(s) == 1 and s["x"][0] == a["x"][0]
    empty = measure_moments(img, [], [], 2.0, variance=1.0)
    assert len(empty) == 0 and "e1_err" in empty.colnames and "flags" in empty.colnames


@pytest.mark.parametrize("kwargs, match", [
    (dict(image=np.zeros(10)), "2-D"),
    (dict(image=np.zeros((3, 4, 5))), "2-D"),
    (dict(image=np.array([["a", "b"], ["c", "d"]])), "numeric"),
    (dict(x=[1.0, 2.0]), "same length"),
    (dict(x=np.zeros((2, 1)), y=np.zeros((2, 1))), "1-D"),
    (dict(x=["a"]), "numbers"),
    (dict(omega=0.0), "positive"),
    (dict(omega=-2.0), "positive"),
    (dict(omega=np.nan), "positive"),
    (dict(omega=[2.0, 2.0]), "one value per object"),
    (dict(variance=np.ones((5, 5))), "shape"),
    (dict(variance=-1.0), ">= 0"),
    (dict(variance=np.full((40, 40), -1.0)), "negative"),
    (dict(mask=np.zeros((5, 5), bool)), "shape"),
    (dict(mask=np.zeros((40, 40), float)), "boolean"),
    (dict(stamp_radius=0), "stamp_radius"),
    (dict(stamp_radius=2.5), "stamp_radius"),
    (dict(max_iter=-1), "max_iter"),
    (dict(centroid_tol=0.0), "centroid_tol"),
])
def test_bad_arguments_raise_data_error(kwargs, match):
    args = dict(image=np.ones((40, 40)), x=[20.0], y=[20.0], omega=2.0)
    args.update(kwargs)
    image, x, y, omega = args.pop("image"), args.pop("x"), args.pop("y"), args.pop("omega")
    with pytest.raises(DataError, match=match):
        measure_moments(image, x, y, omega, **args)


def test_input_order_does_not_matter(gaussians):
    # objects are processed grouped by stamp size and sorted by position;
    # the output follows the input order whatever it is
    g = gaussians
    perm = np.random.default_rng(2).permutation(len(g["omega"]))
    a = measure_moments(g["image"], g["start"][:, 0], g["start"][:, 1], g["omega"], variance=1.0)
    b = measure_moments(g["image"], g["start"][perm, 0], g["start"][perm, 1], g["omega"][perm], variance=1.0)
    for name in a.colnames:
        np.testing.assert_allclose(b[name], a[name][perm], rtol=1e-13, atol=0, err_msg=name)


@pytest.mark.parametrize("fill", [0.0, np.nan, True])
def test_edge_stamps_are_the_image_padded_with_fill(fill):
    # stamps crossing any edge (and one off it entirely), as from the image padded with `fill`
    from ksbcore.moment_kernels import _edge_stamps

    rng = np.random.default_rng(8)
    image = rng.normal(0, 1, (30, 40)) if fill is not True else rng.uniform(size=(30, 40)) > 0.5
    m = 11
    x0 = np.array([-5, 35, 10, -3, 33, -20, 0])
    y0 = np.array([3, 25, -4, 24, -6, 50, 19])
    got = _edge_stamps(image, x0, y0, m, fill)
    padded = np.pad(image.astype(float) if fill is not True else image, m + 25, constant_values=fill)
    want = np.stack([padded[y + m + 25:y + 2 * m + 25, x + m + 25:x + 2 * m + 25] for x, y in zip(x0, y0)])
    assert got.dtype == image.dtype
    np.testing.assert_array_equal(got, want)
