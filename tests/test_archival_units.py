"""Cosmic-ray rejection, detection, masks, star/galaxy classification and the
truth matching on cases with known answers (ksbcore.archival.crreject,
.detect, .masks, .classify, .truth)."""

import math

import numpy as np
import pytest
from astropy.table import Table

from ksbcore import flags as F
from ksbcore.archival.classify import MIN_STAR_R50, classify, stellar_locus
from ksbcore.archival.crreject import combine_exposures
from ksbcore.archival.detect import DETECT_THRESH, detect, detection_kernel
from ksbcore.archival.masks import MAX_FILLED_CORE_PIXELS, chip_mask, filled_core_flags, object_flags
from ksbcore.archival.prepare import _fill_bad, sharp_defects
from ksbcore.archival.truth import MATCH_RADIUS_PX, match_to_truth
from ksbcore.errors import DataError
from ksbcore.moments import measure_moments

GAIN, READ_NOISE = 7.0, 5.0


def _pair(rng, scene_dn, t=(1000.0, 1000.0)):
    """Two exposures of a scene given in DN per second: Poisson + read noise."""
    out = []
    for ti in t:
        electrons = rng.poisson(scene_dn * ti * GAIN).astype(float) + rng.normal(0, READ_NOISE, scene_dn.shape)
        out.append(electrons / GAIN)
    return out


def test_pure_noise_is_not_rejected_and_the_sum_is_unbiased(rng):
    scene = np.full((200, 200), 0.01)  # 10 DN per exposure
    a, b = _pair(rng, scene)
    result = combine_exposures([a, b], [1000.0, 1000.0], GAIN, READ_NOISE)
    # 6 then 4 sigma: a false hit needs a >4 sigma excess of one sample over the other's mean
    assert result.cosmic_rays.mean() < 1e-3
    sigma_sum = np.sqrt(2 * (READ_NOISE / GAIN) ** 2 + 20.0 / GAIN)
    assert abs(np.nanmean(result.data) - 20.0) < 5 * sigma_sum / np.sqrt(result.data.size)
    assert result.exptime_s == 2000.0 and not result.no_data.any()
    assert result.read_noise_dn == pytest.approx(np.sqrt(2) * READ_NOISE / GAIN)


def test_injected_cosmic_rays_are_rejected_with_their_neighbours(rng):
    scene = np.full((100, 100), 0.01)
    a, b = _pair(rng, scene)
    hits = [(10, 10), (50, 60), (80, 20)]
    for y, x in hits:
        a[y, x] += 300.0  # ~2100 e-: a typical hit, > 50 sigma
        a[y, x + 1] += 40.0  # its wing
    result = combine_exposures([a, b], [1000.0, 1000.0], GAIN, READ_NOISE)
    for y, x in hits:
        assert result.cosmic_rays[0, y, x] and not result.cosmic_rays[1, y, x]
        assert result.cosmic_rays[0, y - 1:y + 2, x - 1:x + 2].all()  # the 8 neighbours go too
        # the combined pixel is the clean exposure scaled to the total time
        assert result.data[y, x] == pytest.approx(2 * b[y, x])
        assert result.data[y, x + 1] == pytest.approx(2 * b[y, x + 1])


def test_threshold_uses_gain_and_read_noise(rng):
    # a 5-sigma excess for the gain-7 noise is rejected; with a much larger read noise it is not
    scene = np.zeros((50, 50))
    a, b = np.zeros((50, 50)), np.zeros((50, 50))
    a[25, 25] = 8.0 * READ_NOISE / GAIN * 2
    hit = combine_exposures([a, b], [100.0, 100.0], GAIN, READ_NOISE)
    miss = combine_exposures([a, b], [100.0, 100.0], GAIN, 10 * READ_NOISE)
    assert hit.cosmic_rays[0, 25, 25] and not miss.cosmic_rays[0, 25, 25]
    assert scene.sum() == 0


def test_bright_source_is_kept_and_scales_with_exposure_time(rng):
    yy, xx = np.mgrid[:60, :60]
    star = 5.0 * np.exp(-((xx - 30.3) ** 2 + (yy - 29.8) ** 2) / (2 * 1.0 ** 2)) + 0.01
    a, b = _pair(rng, star, t=(500.0, 1500.0))
    result = combine_exposures([a, b], [500.0, 1500.0], GAIN, READ_NOISE)
    assert not result.cosmic_rays[:, 26:34, 26:34].any()
    assert np.nansum(result.data[26:34, 26:34]) == pytest.approx(np.sum(star[26:34, 26:34]) * 2000.0, rel=0.01)


def test_dq_bad_samples_are_not_used_and_all_bad_is_no_data(rng):
    a, b = _pair(rng, np.full((20, 20), 0.01))
    bad_a, bad_b = np.zeros((20, 20), bool), np.zeros((20, 20), bool)
    bad_a[5, 5] = True
    bad_a[9, 9] = bad_b[9, 9] = True
    a[5, 5] = 1e4  # junk where the DQ file says bad
    result = combine_exposures([a, b], [1000.0, 1000.0], GAIN, READ_NOISE, bad=[bad_a, bad_b])
    assert result.data[5, 5] == pytest.approx(2 * b[5, 5])
    assert result.no_data[9, 9] and np.isnan(result.data[9, 9]) and result.n_used[9, 9] == 0


def test_single_exposure_is_passed_through():
    a = np.arange(16.0).reshape(4, 4)
    result = combine_exposures([a], [10.0], GAIN, READ_NOISE)
    np.testing.assert_allclose(result.data, a)
    assert not result.cosmic_rays.any()


def test_bad_exposure_times_are_refused():
    with pytest.raises(DataError, match="must be positive"):
        combine_exposures([np.zeros((2, 2))] * 2, [10.0, 0.0], GAIN, READ_NOISE)


# --- masks -----------------------------------------------------------------------

def test_saturated_star_masks_halo_bleed_and_diagonal_spikes():
    shape = (300, 300)
    saturated = np.zeros(shape, bool)
    saturated[140:171, 150] = True  # a bleed run along column 150
    saturated[153:158, 148:153] = True  # the core
    mask, stars = chip_mask(shape, saturated=saturated, edge_px=3, vignetted_px=50)
    assert len(stars) == 1
    x0, y0, n = stars[0]
    assert n == saturated.sum()
    assert mask[175, 150] & F.BLEED_COLUMN and mask[135, 151] & F.BLEED_COLUMN  # 5 px beyond the run, +-1 column
    assert not mask[180, 150] & F.BLEED_COLUMN and not mask[155, 155] & F.BLEED_COLUMN
    assert mask[int(y0), int(x0) + 8] & F.NEAR_SATURATED_STAR  # radius 4 + 1.5 sqrt(n) ~ 12 px
    d = 20  # along the diagonals (28 px out), beyond the halo (~15 px)
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        assert mask[int(round(y0 + sy * d)), int(round(x0 + sx * d))] & F.DIFFRACTION_SPIKE
    assert not mask[int(y0), int(x0) + d] & F.DIFFRACTION_SPIKE  # not along the rows
    assert mask[0, 150] & F.CHIP_EDGE and mask[299, 299] & F.CHIP_EDGE and not mask[150, 150] & F.CHIP_EDGE
    assert mask[100, 49] & F.VIGNETTED and mask[49, 100] & F.VIGNETTED and not mask[50, 50] & F.VIGNETTED


def test_object_flags_match_a_brute_force_box(rng):
    mask = np.zeros((80, 90), np.int64)
    mask[rng.integers(0, 80, 40), rng.integers(0, 90, 40)] = F.DQ_BAD_PIXEL
    mask[:, 85:] |= F.CHIP_EDGE
    x, y = rng.uniform(0, 89, 200), rng.uniform(0, 79, 200)
    half = rng.integers(0, 6, 200).astype(float)
    got = object_flags(mask, x, y, half, bits=(F.DQ_BAD_PIXEL, F.CHIP_EDGE))
    for k in range(200):
        ix, iy, h = int(np.floor(x[k] + 0.5)), int(np.floor(y[k] + 0.5)), int(half[k])
        box = mask[max(iy - h, 0):iy + h + 1, max(ix - h, 0):ix + h + 1]
        assert got[k] == int(np.bitwise_or.reduce(box.ravel())), k


# --- classification ---------------------------------------------------------------

def test_stars_galaxies_and_artefacts_are_told_apart(rng):
    n_star, n_gal, n_art = 150, 400, 60
    snr = np.concatenate([rng.uniform(40, 2000, n_star), rng.uniform(5, 500, n_gal), rng.uniform(5, 100, n_art)])
    r50 = np.concatenate([rng.normal(1.0, 0.03, n_star) + 2.0 / snr[:n_star],  # noise widens faint stars a little
                          rng.uniform(1.35, 4.0, n_gal), rng.uniform(0.3, 0.5, n_art)])
    truth = np.array(["star"] * n_star + ["galaxy"] * n_gal + ["artefact"] * n_art)
    saturated = np.zeros(r50.size, bool)
    saturated[:3] = True
    r50[:3] = 2.5  # saturated stars look big
    kind, flags, locus = classify(r50, snr, saturated)
    assert locus.r50 == pytest.approx(1.0, abs=0.03) and locus.width < 0.06
    bright = snr >= 30
    assert np.mean(kind[bright & (truth == "star")] == "star") > 0.97
    assert np.all(kind[truth == "galaxy"] == "galaxy")
    assert np.all(kind[truth == "artefact"] == "artefact")
    assert np.all(flags[kind == "star"] & F.CLASSIFIED_STAR) and np.all(flags[:3] & F.SATURATED)
    assert np.all(flags[kind == "artefact"] & F.ARTEFACT)


def test_no_locus_without_bright_sources_calls_nothing_a_star():
    r50 = np.array([1.0, 1.1, 2.0, 0.4])
    locus = stellar_locus(r50, np.full(4, 10.0), np.zeros(4, bool))
    assert locus.n == 0
    kind, _, _ = classify(r50, np.full(4, 10.0), np.zeros(4, bool))
    assert list(kind) == ["galaxy", "galaxy", "galaxy", "artefact"] and 0.4 < MIN_STAR_R50


# --- detection ----------------------------------------------------------------------------

def test_detection_kernel_is_a_unit_gaussian():
    k = detection_kernel(1.0)
    assert k.shape == (7, 7) and k.sum() == pytest.approx(1.0)
    # the second moment of a unit-sum Gaussian of sigma 1 (truncated at 3 sigma: within 3%)
    yy, xx = np.mgrid[-3:4, -3:4]
    assert np.sum(k * xx ** 2) == pytest.approx(1.0, rel=0.03)
    with pytest.raises(Exception, match="sigma"):
        detection_kernel(0.0)


@pytest.mark.parametrize("kernel_sigma_px", [1.0, 2.0])
def test_detection_threshold_is_in_sigmas_of_the_filtered_noise(kernel_sigma_px):
    # on white noise the filtered image is Gaussian with rms sigma sqrt(sum k^2): the pixels above
    # "thresh" sigmas of it are the Gaussian tail, whatever the kernel (in units of the pixel noise
    # they would be ~none: 2.5 pixel sigmas are 8.9 filtered sigmas for the 1 px kernel).  Also one-pixel
    # objects, whose sep position angle can be a float32 pi/2 that sep's apertures refused.
    noise = np.random.default_rng(11).normal(0.0, 2.0, (400, 400))
    _, segmentation = detect(noise, 2.0, thresh=2.5, minarea=1, kernel_sigma_px=kernel_sigma_px)
    tail = 0.5 * math.erfc(2.5 / math.sqrt(2.0))
    assert 0.8 * tail < np.mean(segmentation > 0) < 1.15 * tail


def test_faint_extended_galaxies_are_detected_and_noise_is_not():
    # 25 round Gaussians of sigma 3 px, peak 1.5 pixel sigmas: through the sigma-1 px filter their peak is
    # 1.5 x 9/10 / 0.282 = 4.8 filtered sigmas, above the 3.5 threshold (with sep's 3x3 filter at 1.5
    # pixel sigmas, the threshold before, 3.8 against 4.0: 15 of the 25 on this noise)
    n, sigma, noise_dn = 400, 3.0, 2.0
    yy, xx = np.mgrid[:n, :n]
    centres = [(x, y) for x in range(40, n - 20, 80) for y in range(40, n - 20, 80)]
    scene = sum(1.5 * noise_dn * np.exp(-0.5 * ((xx - x) ** 2 + (yy - y) ** 2) / sigma ** 2) for x, y in centres)
    noise = np.random.default_rng(5).normal(0.0, noise_dn, (n, n))
    found, _ = detect(scene + noise, noise_dn)
    assert DETECT_THRESH == 3.5
    near = [np.min(np.hypot(found["x"] - x, found["y"] - y)) < 3.0 for x, y in centres]
    assert sum(near) >= 23 and len(found) <= 27
    spurious, _ = detect(noise, noise_dn)
    assert len(spurious) <= 1


def test_truth_matching_takes_the_brightest_input_within_the_radius():
    truth = Table({"x": [100.0, 101.0, 200.0], "y": [100.0, 100.0, 200.0], "mag": [24.0, 21.0, 23.0]})
    assert MATCH_RADIUS_PX == 2.5  # as ksbcore.simulate.fields.match_detections, for the curated catalogues
    idx = match_to_truth([100.2, 200.0 + 2.3, 200.0 + 2.7, 400.0], [100.0, 200.0, 200.0, 400.0], truth)
    assert idx.tolist() == [1, 2, -1, -1]


def test_pixels_sharper_than_any_source_are_found_and_only_those():
    # a star sharper than the WFPC2 PSF (Gaussian sigma 0.5 px: 0.47 of its 3 x 3 in the central pixel), a
    # galaxy (sigma 3 px) with a hot pixel on its peak, and a lone hot pixel: the two hot pixels only
    n, noise = 120, 2.0
    yy, xx = np.mgrid[:n, :n]
    image = np.random.default_rng(4).normal(0.0, noise, (n, n))
    erf = np.vectorize(math.erf)
    pixel = lambda d: 0.5 * (erf((d + 0.5) / (math.sqrt(2) * 0.5)) - erf((d - 0.5) / (math.sqrt(2) * 0.5)))  # noqa: E731
    image += 5000.0 * pixel(xx - 30.0) * pixel(yy - 30.0)  # integrated over the pixels
    image += 40.0 * np.exp(-0.5 * ((xx - 80) ** 2 + (yy - 80) ** 2) / 3.0 ** 2)
    image[80, 80] += 1000.0
    image[20, 90] += 60.0
    found = sharp_defects(image, noise)
    assert sorted(zip(*np.nonzero(found))) == [(20, 90), (80, 80)]


def _elliptical_gaussian(n, x0, y0, sigma, e1):
    q = math.sqrt((1 - e1) / (1 + e1))  # axis ratio of a distortion e1 along x
    yy, xx = np.mgrid[:n, :n]
    return np.exp(-0.5 * (((xx - x0) / (sigma / math.sqrt(q))) ** 2 + ((yy - y0) / (sigma * math.sqrt(q))) ** 2))


@pytest.mark.parametrize("sigma_px, most", [(1.2, 0.017), (1.6, 0.007)])
def test_a_filled_core_pixel_barely_changes_a_lensing_galaxys_ellipticity(sigma_px, most):
    # MAX_FILLED_CORE_PIXELS: a core pixel replaced by the mean of its 8 neighbours (_fill_bad) changes the
    # omega = 2 px ellipticity (|delta e|) of a Gaussian of sigma 1.2 px (d' ~ 1 px, the smallest lensing galaxy) by
    # < 0.017, of 1.6 px by < 0.007, wherever in the core it falls: noise far below the shape noise (0.3)
    image = _elliptical_gaussian(41, 20.2, 19.9, sigma_px, 0.3)
    before = measure_moments(image, [20.2], [19.9], 2.0)
    for dx, dy in [(0, 0), (1, 0), (0, 1), (1, 1), (-1, 0), (0, -1), (-1, -1), (1, -1), (-1, 1)]:
        bad = np.zeros(image.shape, bool)
        bad[20 + dy, 20 + dx] = True
        after = measure_moments(_fill_bad(image, bad), [20.2], [19.9], 2.0)
        change = math.hypot(after["e1"][0] - before["e1"][0], after["e2"][0] - before["e2"][0])
        assert change < most, (dx, dy, change)


def test_a_filled_core_pixel_spoils_a_star():
    # a star (the PSF, sigma ~0.9 px) changes by up to 0.03: more than the PSF model can take (its
    # residuals are ~1e-3), so a star may hold none
    image = _elliptical_gaussian(41, 20.2, 19.9, 0.9, 0.0)
    before = measure_moments(image, [20.2], [19.9], 2.0)
    changes = []
    for dx, dy in [(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)]:
        bad = np.zeros(image.shape, bool)
        bad[20 + dy, 20 + dx] = True
        after = measure_moments(_fill_bad(image, bad), [20.2], [19.9], 2.0)
        changes.append(math.hypot(after["e1"][0] - before["e1"][0], after["e2"][0] - before["e2"][0]))
    assert max(changes) > 0.03


def test_filled_core_pixels_flag_a_star_at_one_and_a_galaxy_past_the_limit():
    n = MAX_FILLED_CORE_PIXELS
    detections = Table({"bad_core": [0, 1, 0, n, 1, 0], "coincident_core": [1, 0, n, 1, n, 0]})
    kind = np.array(["star", "star", "galaxy", "galaxy", "galaxy", "star"])
    flags = filled_core_flags(detections, kind)
    assert n == 2
    assert flags.tolist() == [F.COSMIC_RAY, F.DQ_BAD_PIXEL, 0, F.DQ_BAD_PIXEL | F.COSMIC_RAY,
                              F.DQ_BAD_PIXEL | F.COSMIC_RAY, 0]
