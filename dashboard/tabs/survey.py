"""Survey map: the galaxies of every pointing as whiskers on the chip mosaic,
averaged in cells of each chip and rasterised (:mod:`dashboard.survey`), so
that the page stays light whatever the number of pointings."""

import holoviews as hv
import numpy as np
import panel as pn

from ksbcore.vocabulary import Stage

from .. import plots, survey
from .base import Tab
from .galaxies import SUBSAMPLE_CONTROLS
from .helpers import KEY_PSF, dmap, markdown, no_chip, refs, subsample_selector

#: |e| of the scale key of the rasterised whiskers (one galaxy's e, not a mean: longer).
KEY_GALAXY = 0.5
#: Feed values both maps are drawn from.
SHOWN = ("galaxies", "whisker_scale", "chips", "small_range", "large_min_figures", "e_max", "subsample")


def build(context):
    f = context.feed
    instrument = context.instrument
    axes = plots.mosaic_axes(instrument, instrument.science_chips)
    stage = pn.widgets.RadioButtonGroup(options=[s.title for s in Stage], value=Stage.DAI.title,
                                        button_type="primary", button_style="outline",
                                        css_classes=["ctl-survey-stage"])

    def selected(galaxies, chips, small_range, large_min_figures, e_max, subsample, stage):
        key = ("survey", stage, subsample, tuple(chips), tuple(small_range), large_min_figures, e_max)
        return key, context.memo(key, lambda: survey.sample_mask(
            galaxies, stage, subsample=subsample, small_range=tuple(small_range), large_min=large_min_figures,
            e_max=e_max, chips=chips))

    def cells(galaxies, whisker_scale, chips, small_range, large_min_figures, e_max, subsample, stage):
        key, mask = selected(galaxies, chips, small_range, large_min_figures, e_max, subsample, stage)
        table = context.memo(("cells", *key), lambda: survey.cell_means(
            galaxies, mask, Stage.parse(stage).suffix, instrument, min_count=survey.MIN_PER_CELL))
        return plots.whiskers(table, scale=whisker_scale / KEY_PSF, key_e=KEY_PSF, chips=chips,
                              instrument=instrument, color=plots.PALETTE[2], name="survey_cells",
                              title=f"mean e ({stage}) of {int(mask.sum())} {subsample} galaxies in "
                                    f"{table.meta['cells']}x{table.meta['cells']} cells per chip "
                                    f"({len(table)} cells)")

    def raster(galaxies, whisker_scale, chips, small_range, large_min_figures, e_max, subsample, stage):
        _, mask = selected(galaxies, chips, small_range, large_min_figures, e_max, subsample, stage)
        x_range, y_range = axes["xlim"], axes["ylim"]
        counts, _ = survey.whisker_raster(galaxies, mask, Stage.parse(stage).suffix, whisker_scale / KEY_GALAXY,
                                          instrument, x_range, y_range)
        # log colours from one whisker up (fixed limits: an empty raster has none of its own)
        top = float(np.nanmax(counts)) if np.isfinite(counts).any() else 1.0
        return hv.Image(counts[::-1].astype("float32"), bounds=(x_range[0], y_range[0], x_range[1], y_range[1]),
                        kdims=["X", "Y"], vdims=hv.Dimension("whiskers", label="galaxy whiskers per pixel")).opts(
            cmap="Blues", cnorm="log", clim=(1.0, max(top, 2.0)), colorbar=True,
            clipping_colors={"NaN": (0, 0, 0, 0)})

    def outlines(whisker_scale, stage):
        return plots.whiskers(None, scale=whisker_scale / KEY_GALAXY, key_e=KEY_GALAXY,
                              chips=instrument.science_chips, instrument=instrument, name="survey_every", title="")

    bound = {**refs(f, *SHOWN), "stage": stage}
    every = dmap(raster, **bound)
    # the overlay takes its plot options here (its own win over the layers')
    every_map = (dmap(outlines, whisker_scale=f.param.whisker_scale, stage=stage) * every).opts(hv.opts.Overlay(
        hooks=[plots.named("survey_every")], frame_width=plots.MOSAIC_FRAME, frame_height=plots.MOSAIC_FRAME,
        show_legend=False, title="every galaxy's whisker, rasterised (whiskers per pixel)", **axes))
    return pn.Column(
        markdown("The galaxies of every pointing on the chips, at one correction stage: left, the mean "
                 f"ellipticity in cells of each chip (up to {survey.CELLS}x{survey.CELLS}, fewer where there are "
                 f"not {survey.GALAXIES_PER_CELL} galaxies a cell; cells of at least {survey.MIN_PER_CELL} "
                 "galaxies; after the corrections it should be noise about zero); right, "
                 f"every galaxy's whisker rasterised on the server into {survey.RASTER_PIXELS}x"
                 f"{survey.RASTER_PIXELS} pixels (the number of whiskers through each pixel). Same cuts as the "
                 "profile tabs."),
        pn.Row(subsample_selector(context), stage),
        pn.FlexBox(no_chip(dmap(cells, **bound), f), no_chip(every_map, f), sizing_mode="stretch_width"))


TAB = Tab(name="survey", title="Survey map", build=build, pieces=("galaxies",),
          controls=(*SUBSAMPLE_CONTROLS, "whisker_scale"))
