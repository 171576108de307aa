"""Detection of ksbcore prepare on cases with known answers: the matched-filter
S/N map with each pixel's noise, its false-detection rate in pure noise, the
second (galaxy-sized) map, deblending of faint neighbours, the weight rule's
isophotal area, and saturated stars with their bleed trails (ksbcore.archival.detect,
.masks)."""

import math

import numpy as np
import pytest
from scipy.ndimage import convolve

from ksbcore import flags as F
from ksbcore.archival.detect import (AREA_ISOPHOTE_SIGMA, AREA_KERNEL, DETECT_THRESH, DETECT_WIDE_THRESH, detect,
                                     detection_kernel, snr_map)
from ksbcore.archival.masks import chip_mask


def _gaussian(shape, x0, y0, sigma, flux):
    yy, xx = np.mgrid[:shape[0], :shape[1]]
    return flux / (2 * np.pi * sigma ** 2) * np.exp(-0.5 * ((xx - x0) ** 2 + (yy - y0) ** 2) / sigma ** 2)


def test_snr_map_of_a_source_shaped_like_the_kernel_is_its_matched_snr():
    # a noiseless source of flux F with the kernel's own profile on noise sigma: S/N = F sqrt(sum k^2) / sigma
    k = detection_kernel(1.0)
    image = np.zeros((41, 41))
    image[20 - 3:20 + 4, 20 - 3:20 + 4] = 500.0 * k
    s = snr_map(image, np.full(image.shape, 1.0 / 4.0 ** 2), k)
    assert s[20, 20] == pytest.approx(500.0 * np.sqrt(np.sum(k ** 2)) / 4.0, rel=1e-12)
    assert np.unravel_index(np.argmax(s), s.shape) == (20, 20)


def test_snr_map_of_noise_is_unit_gaussian_whatever_each_pixels_noise():
    # a CR-split pair's noise: sqrt(2) higher where a cosmic ray left one exposure, nothing where none
    rng = np.random.default_rng(3)
    sigma = np.where(rng.uniform(size=(600, 600)) < 0.2, 2.0 * np.sqrt(2.0), 2.0)
    weight = 1.0 / sigma ** 2
    weight[rng.uniform(size=sigma.shape) < 0.01] = 0.0
    s = snr_map(rng.normal(0.0, sigma), weight, detection_kernel(1.0))[10:-10, 10:-10]
    assert abs(np.mean(s)) < 0.02 and np.std(s) == pytest.approx(1.0, abs=0.02)
    # weighting all pixels alike (one noise for the chip), the rejected pixels' noise is in excess
    alike = snr_map(rng.normal(0.0, sigma), np.full(sigma.shape, 0.25), detection_kernel(1.0))[10:-10, 10:-10]
    assert np.std(alike) > 1.05


def test_false_detections_in_pure_noise_are_about_two_per_chip():
    # both maps together, on 800 x 800 white noise (a WF chip): the thresholds of DETECT_THRESH (PSF map)
    # and DETECT_WIDE_THRESH (2 px map) give ~2 false detections per chip (a Poisson mean), the wide map
    # at the PSF map's threshold ~15
    rng = np.random.default_rng(8)
    counts = [len(detect(rng.normal(0.0, 1.0, (800, 800)), 1.0)[0]) for _ in range(4)]
    assert DETECT_THRESH == 3.5 and DETECT_WIDE_THRESH == 4.0
    assert np.mean(counts) <= 4.0
    wide_low = [len(detect(rng.normal(0.0, 1.0, (800, 800)), 1.0, wide_thresh=DETECT_THRESH)[0]) for _ in range(2)]
    assert np.mean(wide_low) > 3 * max(np.mean(counts), 1.0)


def test_cosmic_ray_noise_gives_no_excess_detections_with_its_noise_map():
    # 30% of the pixels with twice the variance: with each pixel's noise the false rate is that of white
    # noise; with the chip's one noise those pixels' fluctuations pass for sources
    rng = np.random.default_rng(9)
    counts, alike = [], []
    for _ in range(3):
        sigma = np.where(rng.uniform(size=(800, 800)) < 0.3, np.sqrt(2.0), 1.0)
        noise = rng.normal(0.0, sigma)
        counts.append(len(detect(noise, sigma)[0]))
        alike.append(len(detect(noise, 1.0)[0]))
    assert np.mean(counts) <= 4.0 and np.mean(alike) > 3 * max(np.mean(counts), 1.0)


def test_the_wide_map_finds_faint_galaxies_larger_than_the_psf():
    # round Gaussians of sigma 3 px and flux 55 sigma: matched S/N F s_k / (sqrt(pi) (s_k^2 + s^2) sigma)
    # is 3.1 through the 1 px kernel (below 3.5) and 4.8 through the 2 px one (above 4.0)
    n, noise_dn = 480, 2.0
    centres = [(x, y) for x in range(40, n - 20, 80) for y in range(40, n - 20, 80)]
    scene = sum(_gaussian((n, n), x, y, 3.0, 55.0 * noise_dn) for x, y in centres)
    for s_k, expected in ((1.0, 3.10), (2.0, 4.77)):
        assert 55.0 * s_k / (math.sqrt(math.pi) * (s_k ** 2 + 9.0)) == pytest.approx(expected, abs=0.01)
    image = scene + np.random.default_rng(12).normal(0.0, noise_dn, (n, n))

    def found(catalogue):
        return sum(np.min(np.hypot(catalogue["x"] - x, catalogue["y"] - y), initial=99.0) < 3.0 for x, y in centres)

    both, _ = detect(image, noise_dn)
    narrow, _ = detect(image, noise_dn, wide_kernel_sigma_px=None)
    assert found(both) >= 0.8 * len(centres) and found(both) - found(narrow) >= 0.25 * len(centres)
    assert len(both) <= len(centres) + 2


def test_a_faint_galaxy_beside_a_bright_one_is_split_off():
    # I ~ 18.6 and 23.6 (a 5 x 10^4 DN galaxy of sigma 6 px, one of 1.5 px 5 mag fainter) 20 px apart on
    # the strip's 4 DN noise: in the S/N map the faint one holds less than SExtractor's 0.005 of the pair
    n, noise_dn = 200, 4.0
    image = _gaussian((n, n), 80.0, 100.0, 6.0, 5.0e4) + _gaussian((n, n), 100.0, 100.0, 1.5, 5.0e4 * 10 ** (-2.0))
    image += np.random.default_rng(2).normal(0.0, noise_dn, (n, n))
    default, _ = detect(image, noise_dn)
    sextractor, _ = detect(image, noise_dn, deblend_cont=0.005)
    near = lambda cat: np.min(np.hypot(cat["x"] - 100.0, cat["y"] - 100.0))  # noqa: E731
    assert near(default) < 1.0 and near(sextractor) > 3.0


def test_weight_rule_area_is_the_isophote_of_sextractors_defaults_whatever_the_threshold():
    n, noise_dn = 160, 2.0
    image = _gaussian((n, n), 80.0, 80.0, 5.0, 5000.0) + np.random.default_rng(4).normal(0.0, noise_dn, (n, n))
    # detection isophotes below and above the default's (S/N 3 and 4.5: 0.85 and 1.27 pixel sigmas of the
    # 1 px filtered image), both outside the area's
    low, seg_low = detect(image, noise_dn, thresh=3.0)
    high, seg_high = detect(image, noise_dn, thresh=4.5)
    i, j = (np.argmin(np.hypot(t["x"] - 80, t["y"] - 80)) for t in (low, high))
    assert low["npix"][i] > high["npix"][j]  # the detection isophotes differ
    # the area: pixels of the object's segment whose 3 x 3 (default.conv) filtered value is above 1.5 sigma
    filtered = convolve(image, AREA_KERNEL, mode="constant")
    expected = int(np.sum((filtered > AREA_ISOPHOTE_SIGMA * noise_dn) & (seg_low == i + 1)))
    assert low["area"][i] == expected
    assert abs(int(low["area"][i]) - int(high["area"][j])) <= 0.05 * expected
    # about the 1.5 sigma isophote of the filtered profile (sigma^2 + 3/8 px^2): pi r^2
    s2 = 25.0 + 0.375
    r2 = -2 * s2 * math.log(AREA_ISOPHOTE_SIGMA * noise_dn * 2 * math.pi * s2 / 5000.0)
    assert low["area"][i] == pytest.approx(math.pi * r2, rel=0.1)


def test_a_saturated_star_with_a_long_trail_is_one_star_centred_on_its_core():
    # the core (5 x 5) at rows 153-157, its bleed trail further up than down (as near a chip edge): one star,
    # centred on the core, not on the trail's middle; two separate saturated regions are two stars
    shape = (300, 300)
    saturated = np.zeros(shape, bool)
    saturated[150:230, 150] = True
    saturated[153:158, 148:153] = True
    saturated[60:63, 60:63] = True
    mask, stars = chip_mask(shape, saturated=saturated, edge_px=3, vignetted_px=50)
    assert len(stars) == 2
    (x0, y0, n), = [s for s in stars if s[0] > 100]
    assert n == saturated[100:, 100:].sum() and abs(x0 - 150.0) < 0.5 and abs(y0 - 155.0) < 12.0
    assert np.mean(np.nonzero(saturated[100:, 100:])[0]) + 100 > 175.0  # the plain mean is on the trail
    assert mask[int(round(y0)), int(round(x0))] & F.NEAR_SATURATED_STAR and mask[229, 150] & F.BLEED_COLUMN
