"""Recovered shear: the shear per pointing and chip against the simulation's input shear,
and m, c of every correction method on the same galaxies (ksbcore.method_bias)."""

import panel as pn

from ksbcore.method_bias import method_bias

from .. import empty, plots, qa_plots
from ..deferred import Deferred
from .base import Tab
from .helpers import dmap, markdown, table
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


def bias_message(value, error):
    """The m, c table's empty state."""
    if error:
        return f"No m and c per method: {literal(error)}"
    return "Running every method on these galaxies (the exact one takes a while the first time)..." \
        if value is None else ""


def bias_caption(value):
    selection = literal(value.meta.get("selection", "")) if value is not None else "the same galaxies"
    return markdown("**m and c of each correction method on the same galaxies** (γ_rec = (1 + m) γ_true + c, "
                    f"per pointing and chip; 1σ from the quoted errors): {selection}.")


def bias_view(context):
    """m, c per method, computed once per setting behind the spinner (cached in the pipeline)."""
    f = context.feed
    frame = pn.widgets.Tabulator(qa_plots.bias_frame(None), disabled=True, show_index=False,
                                 sizing_mode="stretch_width", height=150, name="method_bias")
    bias = Deferred(lambda: method_bias(context.pipeline, context.result.params), panes=[frame])
    bias.param.watch(lambda event: setattr(frame, "value", qa_plots.bias_frame(event.new)), "value")
    f.param.watch(bias.refresh, "shear")
    bias.refresh()
    return pn.Column(pn.bind(bias_caption, bias.param.value),
                     empty.instead(frame, bias_message, value=bias.param.value, error=bias.param.message))


def build(context):
    f = context.feed

    def draw(shear):
        return plots.shear_comparison(shear, title="Recovered shear per chip against the input shear", name="shear")
    numbers = table(pn.bind(lambda shear: shear.to_pandas(), f.param.shear), height=300)
    return pn.Column(pn.bind(caption, f.param.shear),
                     empty.instead(dmap(draw, shear=f.param.shear),
                                   lambda shear: empty.first(empty.no_shear(shear), empty.no_truth(shear)),
                                   width=520, shear=f.param.shear),
                     numbers, bias_view(context))


TAB = Tab(name="shear", title="Recovered shear", build=build, pieces=("shear",),
          controls=("star_field", "omega_star", "fit_order", "method", "distortion", "weight_rule", "omega_min",
                    "omega_fixed", "small_range", "large_min", "e_max", "chips", "shear_sample"))
