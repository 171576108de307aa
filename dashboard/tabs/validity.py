"""Validity (fig:errors): the error model of the corrections from noiseless simulated
galaxies (section "validity")."""

import panel as pn

from ksbcore.vocabulary import moment_chain

from .. import plots, views
from .base import Tab
from .helpers import dmap, markdown, refs


def validity(fitted_psf, kind, omega_star, method, omega_min):
    """The fig:errors table (:func:`dashboard.views.validity_table`); the Gaussian PSF
    where the optics model cannot be made (no GalSim); the moment chain of ``method``."""
    if kind == "optics" and not views.optics_available():
        kind = "gaussian"
    return views.validity_table(kind, omega_star=omega_star, omega_min=omega_min, method=moment_chain(method),
                                psf_model=fitted_psf)


def build(context):
    f = context.feed
    # omega_min too: the simulation's galaxy weight is max(omega_min, d)
    bound = refs(f, "fitted_psf", "validity_psf", "omega_star", "method", "omega_min")

    def panel(draw):
        return dmap(lambda fitted_psf, validity_psf, omega_star, method, omega_min: draw(
            validity(fitted_psf, validity_psf, omega_star, method, omega_min)), **bound)
    note = ("" if views.optics_available() else
            " GalSim is not installed, so the Gaussian PSF is used instead of the optics model.")
    return pn.Column(
        markdown("The validity simulation (section \"validity\"): noiseless elliptical Gaussian galaxies "
                 "convolved with the PSF at chip 2, pixel (100, 100), 10x oversampled, measured with "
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


TAB = Tab(name="validity", title="Validity (fig:errors)", build=build, pieces=("fitted_psf",),
          controls=("star_field", "omega_star", "fit_order", "method", "distortion", "omega_min", "validity_psf"))
