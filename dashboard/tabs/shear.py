"""Recovered shear: the shear per pointing and chip against the simulation's input shear,
and m, c of every correction method on the same galaxies (ksbcore.method_bias)."""

import dataclasses

import panel as pn

from ksbcore.method_bias import METHODS, method_bias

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


#: What the m, c button costs (measured on the shipped sample data: ``python benchmarks/psf_qa.py``).
BIAS_COST = ("runs the paper, improved and exact chains on every galaxy; the exact one fits the pixel PSF model "
             "and deconvolves each galaxy through it: about 20 s of server CPU on the sample data the first "
             "time for these settings (15 s of it the pixel model, shared with the PSF QA tab), then instant "
             "for every session")


def bias_message(value, error, state, has_truth=True):
    """The m, c table's empty state (not asked for, computing, or why there is none)."""
    if not has_truth or error:
        return f"No m and c per method: {literal(error)}"
    if state == "computing":
        return "Computing m and c of every method on these galaxies (the exact method takes a while)..."
    if state == "idle":
        return f"m and c of each method are computed on request: the button {BIAS_COST}."
    return ""


def bias_caption(value):
    selection = literal(value.meta.get("selection", "")) if value is not None else "the same galaxies"
    return markdown("**m and c of each correction method on the same galaxies** (γ_rec = (1 + m) γ_true + c, "
                    f"per pointing and chip; 1σ from the quoted errors): {selection}.")


def bias_key(context):
    """What m, c per method depend on: the data set and every parameter but the method."""
    return ("method_bias", context.pipeline, dataclasses.replace(context.result.params, method=METHODS[0]))


def bias_view(context):
    """m, c per method behind a button (the exact method costs tens of seconds), computed once per
    data set and settings for every session; shown at once when already computed."""
    f = context.feed
    pipeline = context.pipeline
    no_truth = pipeline.dataset.read_truth() is None
    frame = pn.widgets.Tabulator(qa_plots.bias_frame(None), disabled=True, show_index=False,
                                 sizing_mode="stretch_width", height=150, css_classes=["method-bias-table"])
    bias = Deferred(lambda params: method_bias(pipeline, params),
                    lambda: (bias_key(context), {"params": context.result.params}), panes=[frame])
    button = pn.widgets.Button(label="Compute m and c for every method", color="primary",
                               css_classes=["method-bias-button"],
                               description=f"The button {BIAS_COST}.", disabled=no_truth)
    button.on_click(bias.start)
    bias.param.watch(lambda event: setattr(frame, "value", qa_plots.bias_frame(event.new)), "value")
    bias.param.watch(lambda event: setattr(button, "visible", event.new == "idle" and not no_truth), "state")
    f.param.watch(bias.show, "shear")
    if no_truth:
        bias.message = f"{pipeline.dataset.path.name}: no truth table, so no m and c (the data set has no input shear)"
    else:
        bias.show()
    button.visible = bias.state == "idle" and not no_truth
    return pn.Column(pn.bind(bias_caption, bias.param.value), button,
                     empty.instead(frame, lambda value, error, state: bias_message(value, error, state, not no_truth),
                                   value=bias.param.value, error=bias.param.message, state=bias.param.state))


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
          controls=("star_field", "omega_star", "fit_order", "method", "noise_bias", "distortion", "weight_rule",
                    "omega_min", "omega_fixed", "small_range", "large_min", "e_max", "chips", "shear_sample"))
