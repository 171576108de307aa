"""Corrections (fig:correction_small, fig:correction_large): galaxy profiles at each
correction stage."""

import panel as pn

from .. import empty, views
from .base import Tab
from .helpers import markdown, profile_pair, refs, subsample_selector
from .galaxies import SUBSAMPLE, SUBSAMPLE_CONTROLS


def curves(context, sample, bins, chips, small_range, large_min_figures, e_max, stages):
    """The curves of every stage (computed once per setting: showing or hiding stages only
    picks among them); those not in ``stages`` have no table."""
    key = ("corrections", sample, bins, tuple(chips), tuple(small_range), large_min_figures, e_max)
    every = context.memo(key, lambda: views.correction_curves(
        context.result, sample, bins=bins, chips=chips, small_range=tuple(small_range),
        large_min=large_min_figures, e_max=e_max, stages=list(views.STAGE_SUFFIX)))
    shown = [s for s in views.STAGE_SUFFIX if s in stages]
    return [{**curve, "table": curve["table"] if stage in shown else None,
             "errors": stage == "d,a,i" or (bool(shown) and stage == shown[-1])}
            for stage, curve in zip(views.STAGE_SUFFIX, every)]


def build(context):
    f = context.feed

    def draw(galaxies, radial_bins, chips, small_range, large_min_figures, e_max, stages, subsample):
        return curves(context, subsample, radial_bins, chips, small_range, large_min_figures, e_max, stages)

    def title(subsample, **values):
        return f"fig:correction_{subsample}: {subsample} galaxies"
    return pn.Column(markdown(
        "Galaxy profiles at each correction stage (d: camera distortion, a: PSF anisotropy, i: isotropic "
        "PSF). Error bars on the last stage shown; the others are similar."), subsample_selector(context),
        empty.instead(pn.FlexBox(*profile_pair(context, draw, title, "corr",
                                               **refs(f, *SUBSAMPLE, "stages", "subsample")),
                                 sizing_mode="stretch_width"),
                      lambda chips, stages: empty.first(empty.no_chip(chips), empty.no_stage(stages)),
                      **refs(f, "chips", "stages")))


TAB = Tab(name="corrections", title="Corrections", build=build, pieces=("galaxies",),
          controls=(*SUBSAMPLE_CONTROLS, "stages"))
