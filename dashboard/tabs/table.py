"""Table (tab:stats): chip-averaged ellipticities per sample and correction stage, with
ECSV and LaTeX downloads."""

import panel as pn

from .. import views
from .base import Tab
from .helpers import markdown, text_io


def build(context):
    f = context.feed
    table = pn.widgets.Tabulator(pn.bind(views.stats_frame, f.param.stats), disabled=True, show_index=False,
                                 sizing_mode="stretch_width", name="stats_table")
    ecsv = pn.widgets.FileDownload(callback=lambda: text_io(views.stats_ecsv(context.result.stats)),
                                   filename="stats.ecsv", label="Download ECSV", button_type="primary")
    latex = pn.widgets.FileDownload(callback=lambda: text_io(views.stats_latex(context.result.stats)),
                                    filename="stats.tex", label="Download LaTeX", button_type="primary")
    return pn.Column(markdown(
        "tab:stats: chip-averaged ellipticities per sample and correction stage (d: camera distortion, a: "
        "PSF anisotropy, i: isotropic PSF), over the chips chosen; errors are standard errors of the mean "
        "over objects; σ_e² = ⟨e²⟩/2. Large galaxies here use the table's d' bound."),
        pn.Row(ecsv, latex), table)


TAB = Tab(name="table", title="Table (tab:stats)", build=build, pieces=("stats",),
          controls=("star_field", "omega_star", "fit_order", "method", "distortion", "weight_rule", "omega_min",
                    "omega_fixed", "small_range", "large_min", "e_max", "chips"))
