"""PSF fit QA: residual whiskers (fitted and held-out stars), held-out residuals against
magnitude, residuals against fit order."""

import dataclasses

import numpy as np
import panel as pn

from .. import plots, views
from .base import Tab
from .helpers import KEY_PSF, dmap, markdown, no_chip, refs

ORDER_SCAN = range(0, 8)  # PSF fit orders of the residual-vs-order view


def residuals(fitted_psf):
    """Residuals of the fitted and of held-out stars (:func:`ksbcore.psf_quality.residual_tables`)."""
    return views.cached_residuals(fitted_psf)


def order_scan(context):
    """RMS residuals against fit order for the current PSF settings (kept across results:
    it depends on the PSF parameters only, not on the fit order)."""
    return order_scan_of(context.result)


def order_scan_of(result):
    """:func:`order_scan` of a result (a :class:`dashboard.views.LazyResult`)."""
    params = result.params

    def fit(order):
        return result.pipeline.fitted_psf(dataclasses.replace(params, fit_order=int(order)))
    return views.cached_order_scan(dataclasses.replace(params, fit_order=0, e_max=1.0, radial_bins=1,
                                                       small_range=(0.0, 1.0), large_min=0.0), fit, ORDER_SCAN)


def warm(result, state):
    """The residual tables and the order scan of these settings (:attr:`Tab.warm`)."""
    residuals(result.fitted_psf)
    order_scan_of(result)


def build(context):
    f = context.feed

    def residual_whiskers(which, name, title, color):
        def draw(fitted_psf, whisker_scale, chips):
            return plots.whiskers(residuals(fitted_psf)[which], e1="de1", e2="de2", chips=chips,
                                  instrument=context.instrument,
                                  scale=whisker_scale / KEY_PSF, key_e=KEY_PSF, name=name, color=color,
                                  title=title, tooltips=plots.RESIDUAL_TOOLTIPS)
        return no_chip(dmap(draw, **refs(f, "fitted_psf", "whisker_scale", "chips")), f)

    def against_mag(fitted_psf):
        held = residuals(fitted_psf)[1]
        mag = held["mag"] if "mag" in held.colnames else np.full(len(held), np.nan)
        return plots.residual_scatter(mag, held["de1"], held["de2"], xlabel="magnitude (catalogue mag)",
                                      title="Held-out residuals against magnitude", name="residual_mag")

    def against_order(fitted_psf):
        return plots.order_curve(order_scan(context), title="Residuals against PSF fit order",
                                 name="residual_order")
    return pn.Column(
        markdown("Quality of the PSF fit: star minus model ellipticity for the stars in the fit and for "
                 "stars held out of it (5-fold cross-validation), against magnitude and fit order."),
        pn.FlexBox(residual_whiskers(0, "residual_fit", "Residuals star - model, fitted stars", plots.PALETTE[1]),
                   residual_whiskers(1, "residual_heldout", "Residuals star - model, held out (5-fold)",
                                     plots.PALETTE[4]),
                   dmap(against_mag, fitted_psf=f.param.fitted_psf),
                   dmap(against_order, fitted_psf=f.param.fitted_psf), sizing_mode="stretch_width"))


TAB = Tab(name="psf_qa", title="PSF fit QA", build=build, pieces=("fitted_psf",), warm=warm,
          controls=("star_field", "omega_star", "fit_order", "method", "distortion", "chips", "whisker_scale"))
