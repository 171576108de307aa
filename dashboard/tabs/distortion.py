"""Camera distortion (fig:wf_shear): whiskers of the ellipticity the camera gives a round source."""

import panel as pn

from .. import empty, plots
from .base import Tab
from ..text import literal
from .helpers import KEY_SMALL, WHISKER_WIDTH, dmap, markdown, refs


def build(context):
    f = context.feed

    def draw(distortion_grid, whisker_scale, chips, distortion_solution):
        return plots.whiskers(distortion_grid, scale=whisker_scale / KEY_SMALL, key_e=KEY_SMALL, chips=chips,
                              instrument=context.instrument,
                              title=f"fig:wf_shear: camera distortion e^φ = 2γ ({distortion_solution})",
                              name="wf_shear", color="#000000")
    text = (f"The ellipticity the {literal(context.instrument.name)} camera distortion gives an intrinsically "
            f"round source (eq:epsilon_phi). {context.instrument.mosaic_note} Whiskers are spin 2: angle "
            "atan2(e2, e1)/2, length ∝ |e|.")
    plot = dmap(draw, **refs(f, "distortion_grid", "whisker_scale", "chips"), distortion_solution=f.param.distortion)
    return pn.Column(markdown(text), empty.instead(
        plot, lambda chips, distortion: empty.first(empty.no_distortion(distortion), empty.no_chip(chips)),
        width=WHISKER_WIDTH, **refs(f, "chips", "distortion")))


TAB = Tab(name="distortion", title="Camera distortion", build=build, pieces=("distortion_grid",),
          controls=("distortion", "chips", "whisker_scale"))
