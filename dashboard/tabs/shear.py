"""Recovered shear: the shear per pointing and chip against the simulation's input shear."""

import panel as pn

from .. import empty, plots
from .base import Tab
from .helpers import dmap, markdown
from ..text import literal


def caption(shear):
    """The text above the plot: the sample, the truth and the fit against it."""
    truth = "Input shear from the simulation's truth table." if "gamma1_true" in shear.colnames else ""
    fit = shear.meta.get("truth_fit")  # computed with the shear table (Pipeline.shear_table)
    if fit is not None:
        truth += (f" χ² = {fit['chi2']:.1f} for {fit['dof']} dof; fit γ_rec = (1 + m) γ_true + c: "
                  f"m = {fit['m']:+.3f} ± {fit['m_err']:.3f}, c₁ = {fit['c1']:+.4f} ± "
                  f"{fit['c1_err']:.4f}, c₂ = {fit['c2']:+.4f} ± {fit['c2_err']:.4f}.")
    elif "truth_fit_error" in shear.meta:
        truth += f" No fit against the input: {literal(shear.meta['truth_fit_error'])}."
    sample = literal(shear.meta.get("sample", "the galaxies"))
    return markdown(f"Shear from {sample}; 1σ errors. {truth}")


def build(context):
    f = context.feed

    def draw(shear):
        return plots.shear_comparison(shear, title="Recovered shear per chip against the input shear", name="shear")
    table = pn.widgets.Tabulator(pn.bind(lambda shear: shear.to_pandas(), f.param.shear), disabled=True,
                                 show_index=False, sizing_mode="stretch_width", height=300)
    return pn.Column(pn.bind(caption, f.param.shear),
                     empty.instead(dmap(draw, shear=f.param.shear),
                                   lambda shear: empty.first(empty.no_shear(shear), empty.no_truth(shear)),
                                   width=520, shear=f.param.shear),
                     table)


TAB = Tab(name="shear", title="Recovered shear", build=build, pieces=("shear",),
          controls=("star_field", "omega_star", "fit_order", "method", "distortion", "weight_rule", "omega_min",
                    "omega_fixed", "small_range", "large_min", "e_max", "chips", "shear_sample"))
