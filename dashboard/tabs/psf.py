"""PSF: star whiskers per star field (fig:m4ellipt, fig:ngc6572), the fitted PSF (fig:m4sm),
the model PSF per focus (fig:tt), and the stamps of selected stars."""

import panel as pn

from .. import empty, plots
from .base import Tab
from .helpers import (KEY_PSF, WHISKER_WIDTH, markdown, no_chip, placeholder, refs, selection_frame,
                      stamp_strip, star_whiskers, table, whisker_plot)


def build(context):
    f = context.feed
    fields = [spec.name for spec in context.dataset.of_kind("stars")]
    stars = [star_whiskers(context, field, i) for i, field in enumerate(fields)]

    def fitted(psf_grid, fit_order):
        return psf_grid, (f"fig:m4sm: fitted PSF ({'+'.join(context.result.params.star_fields)}, "
                          f"order {fit_order}; weight- and camera-corrected)")

    def model(model_psf_by_focus, focus):
        return (model_psf_by_focus.get(focus),
                f"fig:tt: model PSF at focus {focus} (with camera distortion)")
    strip = stamp_strip(context)
    # the moments table is made at the first selection (a Tabulator costs the page a fair part of
    # a second to set up, and it is empty until then)
    moments = placeholder()

    def show_moments(*_):
        if f.inspect and f.inspect[1]:
            context.later(moments, lambda: table(pn.bind(selection_frame, f.param.inspect, f.param.stars,
                                                         f.param.fitted_psf), height=200))
    f.param.watch(show_moments, "inspect")
    show_moments()
    return pn.Column(
        markdown("Star ellipticities (raw, weighted with ω*), the PSF model fitted to the selected stars "
                 "and the model PSF per focus. **Tap or box-select stars** on a star plot to see their "
                 "stamps, moments and the fitted PSF there."),
        # the stamps sit inside the FlexBox: a figure after a FlexBox leaves the FlexBox's
        # figures unpainted (Panel 1.9 / Bokeh 3.9)
        pn.FlexBox(*stars, no_chip(whisker_plot(context, "psf_fit", fitted, refs(f, "psf_grid", "fit_order"),
                                                key_e=KEY_PSF, color=plots.PALETTE[2]), f),
                   empty.instead(
                       pn.Column(pn.widgets.Select.from_param(context.state.param.focus, width=200),
                                 whisker_plot(context, "model_psf", model, refs(f, "model_psf_by_focus", "focus"),
                                              key_e=KEY_PSF, color=plots.PALETTE[3])),
                       lambda model_psf_by_focus, chips: empty.first(empty.no_model_psf(model_psf_by_focus),
                                                                     empty.no_chip(chips)),
                       width=WHISKER_WIDTH, **refs(f, "model_psf_by_focus", "chips")),
                   strip, sizing_mode="stretch_width"),
        moments)


TAB = Tab(name="psf", title="PSF", build=build, pieces=("stars", "psf_grid", "model_psf_by_focus", "fitted_psf"),
          controls=("star_field", "omega_star", "fit_order", "method", "distortion", "chips", "whisker_scale",
                    "focus"))
