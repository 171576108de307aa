"""Table (tab:stats): chip-averaged ellipticities per sample and correction stage, with
LaTeX and (under the table, as every table's, :mod:`dashboard.export`) ECSV downloads."""

import panel as pn

from .. import empty, export, views
from .base import Tab
from .helpers import markdown, table, text_io


def build(context):
    f = context.feed
    stats = table(pn.bind(views.stats_frame, f.param.stats), name="stats_table",
                  widths={"sample": "13%", "corrections": "8%", "n": "4%"})
    # its ECSV download (dashboard.export, under the table) is tab:stats itself, units and every parameter
    export.provide(stats, lambda: context.result.stats, what="tab:stats: chip-averaged ellipticities per sample "
                   "and correction stage")
    latex = pn.widgets.FileDownload(callback=lambda: text_io(views.stats_latex(context.result.stats)),
                                    filename="stats.tex", label="Download LaTeX", button_type="primary")
    return pn.Column(markdown(
        "tab:stats: chip-averaged ellipticities per sample and correction stage (d: camera distortion, a: "
        "PSF anisotropy, i: isotropic PSF), over the chips chosen; errors are standard errors of the mean "
        "over objects; σ_e² = ⟨e²⟩/2. Large galaxies here use the table's d' bound."),
        pn.Row(latex),
        # with no chip ticked there is no average to show (the pipeline would average every chip)
        empty.instead(stats, empty.no_chip, chips=f.param.chips))


TAB = Tab(name="table", title="Table (tab:stats)", build=build, pieces=("stats",),
          controls=("star_field", "omega_star", "fit_order", "method", "distortion", "weight_rule", "omega_min",
                    "omega_fixed", "small_range", "large_min", "e_max", "chips"))
