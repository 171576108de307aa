"""Galaxies vs model (fig:er_small, fig:er_large): raw galaxy profiles per size subsample
with the stars, the camera distortion and the eq:comb prediction."""

import panel as pn

from .. import empty, views
from .base import Tab
from .helpers import markdown, profile_pair, refs, subsample_selector

#: Feed values the galaxy profiles are drawn from (also the corrections tab's).
SUBSAMPLE = ("galaxies", "radial_bins", "chips", "small_range", "large_min_figures", "e_max")
#: Controls that change a galaxy-profile tab.
SUBSAMPLE_CONTROLS = ("star_field", "omega_star", "fit_order", "method", "distortion", "weight_rule",
                      "omega_min", "omega_fixed", "small_range", "large_min_figures", "e_max", "chips",
                      "radial_bins", "subsample")


def curves(context, sample, bins, chips, small_range, large_min_figures, e_max):
    """The fig:er_<sample> curves (:func:`dashboard.views.galaxy_curves`), once per result and setting."""
    key = ("galaxies", sample, bins, tuple(chips), tuple(small_range), large_min_figures, e_max)
    return context.memo(key, lambda: views.galaxy_curves(
        context.result, sample, bins=bins, chips=chips, small_range=tuple(small_range),
        large_min=large_min_figures, e_max=e_max))


def build(context):
    f = context.feed

    def draw(galaxies, radial_bins, chips, small_range, large_min_figures, e_max, subsample):
        return curves(context, subsample, radial_bins, chips, small_range, large_min_figures, e_max)

    def title(subsample, **values):
        return f"fig:er_{subsample}: {subsample} galaxies (raw)"
    return pn.Column(markdown(
        "Raw galaxy profiles per size subsample (small: d' in the small range; large: d' above the figures' "
        "bound), with the combined stars (the d → 0 limit), the camera distortion (d → ∞) and the "
        "simplified model eq:comb for the same galaxies."), subsample_selector(context),
        empty.instead(pn.FlexBox(*profile_pair(context, draw, title, "er", **refs(f, *SUBSAMPLE, "subsample")),
                                 sizing_mode="stretch_width"), empty.no_chip, chips=f.param.chips))


TAB = Tab(name="galaxies", title="Galaxies vs model", build=build, pieces=("galaxies", "stars", "distortion_grid"),
          controls=SUBSAMPLE_CONTROLS)
