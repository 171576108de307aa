"""Camera distortion (fig:wf_shear): whiskers of the ellipticity the camera gives a round source."""

import panel as pn

from .. import empty
from .base import Tab
from ..text import literal
from .helpers import KEY_SMALL, WHISKER_WIDTH, markdown, refs, whisker_plot


def build(context):
    f = context.feed

    def draw(distortion_grid, distortion_solution):
        return distortion_grid, f"fig:wf_shear: camera distortion e^φ = 2γ ({distortion_solution})"
    text = (f"The ellipticity the {literal(context.instrument.name)} camera distortion gives an intrinsically "
            f"round source (eq:epsilon_phi). {context.instrument.mosaic_note} Whiskers are spin 2: angle "
            "atan2(e2, e1)/2, length ∝ |e|.")
    plot = whisker_plot(context, "wf_shear", draw, {**refs(f, "distortion_grid"), "distortion_solution": f.param.distortion},
                        key_e=KEY_SMALL, color="#000000")
    return pn.Column(markdown(text), empty.instead(
        plot, lambda chips, distortion: empty.first(empty.no_distortion(distortion), empty.no_chip(chips)),
        width=WHISKER_WIDTH, **refs(f, "chips", "distortion")))


TAB = Tab(name="distortion", title="Camera distortion", build=build, pieces=("distortion_grid",),
          controls=("distortion", "chips", "whisker_scale"))
