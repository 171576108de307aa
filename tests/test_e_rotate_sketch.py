"""The teaching tab's fig:e_rotate sketches (dashboard.plots.e_rotate_pattern): ellipses
turned as the rotated ellipticity they illustrate says, drawn as one light Bokeh figure."""

import numpy as np
import pytest

from dashboard import plots
from ksbcore.shapes import ellipticity_from_rotated


@pytest.mark.parametrize("e1r, e2r, offset", [(0.4, 0.0, 0.0), (-0.4, 0.0, np.pi / 2),
                                              (0.0, 0.4, np.pi / 4), (0.0, -0.4, -np.pi / 4)])
def test_the_e_rotate_sketch_turns_its_ellipses_as_the_rotated_ellipticity_says(e1r, e2r, offset):
    """fig:e_rotate: e1r > 0 radial, < 0 tangential; e2r > 0 turned 45 degrees anti-clockwise
    from radial, < 0 clockwise (the teaching tab's plain Bokeh sketches draw these outlines)."""
    nx, ny = 800, 800
    xs, ys = plots.e_rotate_ellipses(e1r, e2r, rotate=ellipticity_from_rotated, chip_shape=(nx, ny))
    assert len(xs) == 24
    centre = np.array([(nx - 1) / 2, (ny - 1) / 2])
    for x, y in zip(xs, ys):
        middle = np.array([x[:-1].mean(), y[:-1].mean()])
        far = np.argmax(np.hypot(x - middle[0], y - middle[1]))
        major = np.arctan2(y[far] - middle[1], x[far] - middle[0])
        polar = np.arctan2(*(middle - centre)[::-1])
        turn = (major - polar - offset + np.pi / 2) % np.pi - np.pi / 2  # axes: modulo pi
        assert abs(turn) < 0.07, (e1r, e2r, np.degrees(turn))
        # axis ratio (1 - e) / (1 + e) for |e| = 0.4 (distortion): minor/major = sqrt(0.6 / 1.4)
        radii = np.hypot(x - middle[0], y - middle[1])
        assert radii.min() / radii.max() == pytest.approx(np.sqrt(0.6 / 1.4), rel=0.02)


def test_the_e_rotate_sketch_is_one_light_figure():
    fig = plots.e_rotate_pattern(0.4, 0.0, title="e1r > 0: radial", rotate=ellipticity_from_rotated,
                                 chip_shape=(800, 800), name="e_rotate_0")
    assert fig.name == "e_rotate_0" and fig.title.text == "e1r > 0: radial"
    lines = [r for r in fig.renderers if type(r.glyph).__name__ == "MultiLine"]
    assert len(lines) == 1 and len(lines[0].data_source.data["xs"]) == 24
