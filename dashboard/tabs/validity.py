"""Validity (fig:errors): the error model of the corrections from noiseless simulated
galaxies (section "validity")."""

import panel as pn

from ksbcore import validity as simulation
from ksbcore.vocabulary import moment_chain

from .. import plots
from .base import Tab
from ..text import literal
from .helpers import dmap, markdown, refs


def validity(fitted_psf, kind, omega_star, method, omega_min, instrument):
    """The fig:errors table (:func:`ksbcore.validity.validity_table`); the Gaussian PSF
    where the optics model cannot be made (no GalSim, or none of the instrument);
    the moment chain of ``method``."""
    if kind == "optics" and not simulation.optics_available(instrument):
        kind = "gaussian"
    return simulation.validity_table(kind, omega_star=omega_star, omega_min=omega_min, method=moment_chain(method),
                                     fitted_psf=fitted_psf, instrument=instrument)


def build(context):
    f = context.feed
    # omega_min too: the simulation's galaxy weight is max(omega_min, d)
    bound = refs(f, "fitted_psf", "validity_psf", "omega_star", "method", "omega_min")

    def panel(draw):
        return dmap(lambda fitted_psf, validity_psf, omega_star, method, omega_min: draw(
            validity(fitted_psf, validity_psf, omega_star, method, omega_min, context.instrument)), **bound)
    instrument = context.instrument
    note = ("" if simulation.optics_available(instrument) else
            f" There is no optical PSF model of {literal(instrument.name)} here (it needs GalSim), so the "
            "Gaussian PSF is used instead of the optics model.")
    chip, x, y = instrument.reference_position()
    where = f"{literal(instrument.chip_name(chip))}, pixel ({x:g}, {y:g})"
    return pn.Column(
        markdown("The validity simulation (section \"validity\"): noiseless elliptical Gaussian galaxies "
                 f"convolved with the PSF at {where}, {1 / simulation.SCALE:g}x oversampled, measured with "
                 "ω = max(ω_min, d), corrected, and compared with the true weighted ellipticity; "
                 "Δe = Δe(0) + f(e) ê (eq:error_model), h = [f' + f/e]/2 (eq:delta_delta_e). "
                 "The first view of a new setting takes a few seconds. With the exact method (pixels "
                 "deconvolved, no moment corrections) this view shows the improved moment chain." + note),
        context.busy_link(pn.widgets.RadioButtonGroup.from_param(context.state.param.validity_psf,
                                                                 button_type="primary", button_style="outline"),
                          "validity_psf"),
        pn.FlexBox(
            panel(lambda t: plots.validity_constant(t, title="fig:errors (a): constant term Δe(0)", name="errors_a")),
            panel(lambda t: plots.validity_panel(t, "f", title="fig:errors (b): radial term f(e)", name="errors_b",
                                                 ylabel="f(e)")),
            panel(lambda t: plots.validity_panel(t, "h_delta", title="fig:errors (c): h(e) δe, δe = 0.05",
                                                 name="errors_c", ylabel="h(e) δe")), sizing_mode="stretch_width"))


def warm(result, state):
    """The fig:errors table of these settings (:attr:`Tab.warm`): a GalSim simulation, seconds."""
    validity(result.fitted_psf, state.validity_psf, state.omega_star, state.method, state.omega_min,
             result.instrument)


TAB = Tab(name="validity", title="Validity (fig:errors)", build=build, pieces=("fitted_psf",), warm=warm,
          controls=("star_field", "omega_star", "fit_order", "method", "distortion", "omega_min", "validity_psf"))
