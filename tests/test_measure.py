"""ksbcore.measure: a field measured after its sky, the sky and noise computed once per image."""

import numpy as np
from astropy.table import Table

import ksbcore.measure as measure
from ksbcore.io import ChipImage


def _field(rng):
    yy, xx = np.mgrid[:120, :100]
    image = 40.0 + rng.normal(0, 2.0, (120, 100))
    for x, y in ((30.2, 40.7), (70.6, 80.1)):
        image += 500 * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 1.5**2))
    catalogue = Table({"x": [30.0, 71.0], "y": [41.0, 80.0], "chip": [2, 2]})
    return image, catalogue


def test_sky_and_noise_once_per_chip_image_and_same_result(monkeypatch):
    rng = np.random.default_rng(3)
    image, catalogue = _field(rng)
    calls = []
    real = measure.sky_and_noise
    monkeypatch.setattr(measure, "sky_and_noise", lambda a: calls.append(1) or real(a))
    chip = ChipImage(2, image, None, "test")
    first = measure.measure_field({2: chip}, catalogue, 2.0)
    second = measure.measure_field({2: chip}, catalogue, 3.0)  # other weights, same image
    assert len(calls) == 1
    plain = [measure.measure_field({2: image}, catalogue, w) for w in (2.0, 3.0)]  # arrays: computed each time
    assert len(calls) == 3
    for got, want in zip((first, second), plain):
        for name in want.colnames:
            np.testing.assert_array_equal(got[name], want[name])
    sky, noise = real(image)
    assert abs(sky - 40.0) < 0.3 and abs(noise - 2.0) < 0.1
    np.testing.assert_array_equal(first["sky"], sky)
    np.testing.assert_array_equal(first["noise"], noise)
