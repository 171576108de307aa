"""Profiles (fig:inst): rotated ellipticity of stars, model PSF and camera distortion
against radius from the chip centre."""

import panel as pn

from .. import empty, views
from .base import Tab
from .helpers import markdown, profile_pair, refs


def curves(context, radial_bins, chips):
    """The fig:inst curves (:func:`dashboard.views.inst_curves`), once per result and setting."""
    return context.memo(("inst", radial_bins, tuple(chips)),
                        lambda: views.inst_curves(context.result, bins=radial_bins, chips=chips))


def build(context):
    f = context.feed

    def draw(stars, model_psf_by_focus, distortion_grid, radial_bins, chips):
        return curves(context, radial_bins, chips)
    return pn.Column(
        markdown("Rotated ellipticity about each chip centre (e1r > 0 radial, < 0 tangential; e2r > 0 "
                 "anti-clockwise swirl), averaged over the chips: star fields (solid), model PSF per focus "
                 "(dashed), camera distortion (dot-dash). Error bars: standard error of the mean per bin."),
        empty.instead(pn.FlexBox(*profile_pair(context, draw, "fig:inst", "inst",
                                               **refs(f, "stars", "model_psf_by_focus", "distortion_grid",
                                                      "radial_bins", "chips")),
                                 sizing_mode="stretch_width"), empty.no_chip, chips=f.param.chips))


TAB = Tab(name="profiles", title="Profiles (fig:inst)", build=build,
          pieces=("stars", "model_psf_by_focus", "distortion_grid"),
          controls=("star_field", "omega_star", "method", "distortion", "chips", "radial_bins"))
