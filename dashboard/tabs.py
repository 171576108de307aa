"""The content of each tab: plots bound to the tab's :class:`~dashboard.feed.Feed`.

:class:`TabContents` is the part of :class:`dashboard.viewer.Dashboard` that
builds a tab the first time it is shown (``_tab_<view>``): HoloViews
DynamicMaps and Bokeh figures bound to the feed's parameters, so that a
change redraws in place; an empty state (:mod:`dashboard.empty`) in a plot's
place when it has nothing true to show.  It uses the dashboard's state,
result, memoised view data and what-if cache (see the viewer).
"""

import io

import holoviews as hv
import numpy as np
import panel as pn

from ksbcore.shapes import rotate_spinor

from . import empty, plots, profiles, views
from .text import literal

# |e| of the scale key: PSF whiskers and their residuals (star - model: same scale, so comparable), and
# the camera distortion (ten times smaller)
KEY_PSF, KEY_SMALL = 0.1, 0.01


def _dmap(function, **references):
    """A DynamicMap of ``function`` bound to parameters (updates in place)."""
    return hv.DynamicMap(pn.bind(function, **references))


#: Width of a message in a whisker plot's place (its frame and axes), screen px.
_WHISKER_WIDTH = plots.MOSAIC_FRAME + 110


def _no_chip(plot, feed):
    """``plot``, or a message in its place while no chip is ticked."""
    return empty.instead(plot, empty.no_chip, width=_WHISKER_WIDTH, chips=feed.param.chips)


def _markdown(text, **kwargs):
    return pn.pane.Markdown(text, sizing_mode="stretch_width", **kwargs)


class TabContents:
    """The tabs' content (a mixin of :class:`dashboard.viewer.Dashboard`)."""

    # -- plots ----------------------------------------------------------------------

    def _profile_pair(self, curves_of, title, name, **refs):
        """Two profile figures (<e1r>, <e2r>) of the same curves, side by side,
        redrawn in place when a bound value changes.  ``title`` is a string or
        a callable of the bound values."""
        figures = [profiles.ProfileFigure(c, f"{name}_{c}") for c in ("e1r", "e2r")]

        def draw(**values):
            curves = curves_of(**values)
            heading = title(**values) if callable(title) else title
            for fig in figures:
                fig.update(curves, f"{heading}: <{fig.component}>")
        draw(**{k: getattr(ref.owner, ref.name) for k, ref in refs.items()})
        pn.bind(draw, watch=True, **refs)
        return [pn.pane.Bokeh(fig.figure) for fig in figures]

    @staticmethod
    def _refs(feed, *names):
        return {n: feed.param[n] for n in names}

    def _star_whiskers(self, feed, field, index):
        figure = {0: "fig:m4ellipt", 1: "fig:ngc6572"}.get(index, "stars")

        def draw(stars, whisker_scale, chips):
            table = stars.get(field)
            if table is not None:  # whiskers of the stars the PSF model uses, as the paper's figures
                table = table[views.good_stars(table)]
            return plots.whiskers(table, scale=whisker_scale / KEY_PSF, key_e=KEY_PSF, chips=chips,
                                  title="", name=f"stars_{index}", color=plots.PALETTE[index % 2])

        def points(stars, chips):  # every star, rejected ones too, can be selected
            return plots.star_points(stars.get(field), chips)
        whiskers = _dmap(draw, **self._refs(feed, "stars", "whisker_scale", "chips"))
        markers = _dmap(points, **self._refs(feed, "stars", "chips"))
        selection = hv.streams.Selection1D(source=markers)
        selection.param.watch(lambda event: self._on_select(field, event.new), "index")
        # the overlay of the two DynamicMaps takes its plot options here (its own win over the layers')
        return _no_chip((whiskers * markers).opts(hv.opts.Overlay(
            hooks=[plots.named(f"stars_{index}")], frame_width=plots.MOSAIC_FRAME, frame_height=plots.MOSAIC_FRAME,
            show_legend=False, xlim=(-900, 900), ylim=(-900, 900), xlabel="mosaic X (WF px)",
            ylabel="mosaic Y (WF px)", title=f"{figure}: stars {field} (raw, weighted with ω*; grey: all stars)")),
            feed)

    def _on_select(self, field, index):
        table = self.result.stars.get(field)
        if table is None:
            return
        on_chips = np.flatnonzero(np.isin(np.asarray(table["chip"]), list(self.state.chips)))
        rows = [int(on_chips[i]) for i in index if 0 <= i < on_chips.size]
        self.inspect = (field, rows)

    def _stamps(self, inspect):
        if not inspect or not inspect[1]:
            return plots.stamp_strip([], title="Select stars (tap or box select) on a star whisker plot",
                                     name="stamps")
        field, rows = inspect
        images = self._field_images(field)
        return plots.stamp_strip(views.stamps(images, self.result.stars[field], rows[:8]),
                                 title=f"{field}: {len(rows)} star(s) selected (first 8 shown)", name="stamps")

    def _field_images(self, field):
        inputs = getattr(self.pipeline, "_field_inputs", None)  # the pipeline's cached images, not a copy
        if inputs is not None:
            return inputs(field)[0]
        return self.dataset.field(field).read_images()

    def _selection_frame(self, inspect, stars, psf_model):
        import pandas as pd

        if not inspect or not inspect[1] or inspect[0] not in stars:
            return pd.DataFrame({"row": []})
        field, rows = inspect
        table = stars[field]
        there = psf_model.evaluate(np.asarray(table["chip"])[rows], np.asarray(table["x"])[rows],
                                   np.asarray(table["y"])[rows])
        return views.selection_table(table, rows, there)

    # -- tabs -----------------------------------------------------------------------

    def _tab_distortion(self):
        f = self.feeds["distortion"]

        def draw(distortion_grid, whisker_scale, chips, distortion_solution):
            return plots.whiskers(distortion_grid, scale=whisker_scale / KEY_SMALL, key_e=KEY_SMALL, chips=chips,
                                  title=f"fig:wf_shear: camera distortion e^φ = 2γ ({distortion_solution})",
                                  name="wf_shear", color="#000000")
        text = ("The ellipticity the WFPC2 camera distortion gives an intrinsically round source "
                "(eq:epsilon_phi). Chips WF2, WF3, WF4 are upper left, lower left and lower right (PC1, not "
                "shown, would be upper right). Whiskers are spin 2: angle atan2(e2, e1)/2, length ∝ |e|.")
        plot = _dmap(draw, **self._refs(f, "distortion_grid", "whisker_scale", "chips"),
                     distortion_solution=f.param.distortion)
        return pn.Column(_markdown(text), empty.instead(
            plot, lambda chips, distortion: empty.first(empty.no_distortion(distortion), empty.no_chip(chips)),
            width=_WHISKER_WIDTH, **self._refs(f, "chips", "distortion")))

    def _tab_psf(self):
        f = self.feeds["psf"]
        fields = [spec.name for spec in self.dataset.of_kind("stars")]
        stars = [self._star_whiskers(f, field, i) for i, field in enumerate(fields)]

        def fitted(psf_grid, whisker_scale, chips, fit_order):
            return plots.whiskers(psf_grid, scale=whisker_scale / KEY_PSF, key_e=KEY_PSF, chips=chips,
                                  title=f"fig:m4sm: fitted PSF ({'+'.join(self.result.params.star_fields)}, "
                                        f"order {fit_order}; weight- and camera-corrected)",
                                  name="psf_fit", color=plots.PALETTE[2])

        def model(model_psf, focus, whisker_scale, chips):
            return plots.whiskers(model_psf.get(focus), scale=whisker_scale / KEY_PSF, key_e=KEY_PSF, chips=chips,
                                  title=f"fig:tt: model PSF at focus {focus} (with camera distortion)",
                                  name="model_psf", color=plots.PALETTE[3])
        stamps = _dmap(self._stamps, inspect=f.param.inspect)
        table = pn.widgets.Tabulator(pn.bind(self._selection_frame, f.param.inspect, f.param.stars,
                                             f.param.psf_model),
                                     disabled=True, show_index=False, height=200, sizing_mode="stretch_width")
        return pn.Column(
            _markdown("Star ellipticities (raw, weighted with ω*), the PSF model fitted to the selected stars "
                      "and the model PSF per focus. **Tap or box-select stars** on a star plot to see their "
                      "stamps, moments and the fitted PSF there."),
            # the stamps sit inside the FlexBox: a figure after a FlexBox leaves the FlexBox's
            # figures unpainted (Panel 1.9 / Bokeh 3.9)
            pn.FlexBox(*stars, _no_chip(_dmap(fitted, **self._refs(f, "psf_grid", "whisker_scale", "chips",
                                                                  "fit_order")), f),
                       empty.instead(
                           pn.Column(pn.widgets.Select.from_param(self.state.param.focus, width=200),
                                     _dmap(model, **self._refs(f, "model_psf", "focus", "whisker_scale", "chips"))),
                           lambda model_psf, chips: empty.first(empty.no_model_psf(model_psf), empty.no_chip(chips)),
                           width=_WHISKER_WIDTH, **self._refs(f, "model_psf", "chips")),
                       stamps, sizing_mode="stretch_width"),
            table)

    def _tab_psf_qa(self):
        f = self.feeds["psf_qa"]

        def residual_whiskers(which, name, title, color):
            def draw(psf_model, whisker_scale, chips):
                return plots.whiskers(self.residuals(psf_model)[which], e1="de1", e2="de2", chips=chips,
                                      scale=whisker_scale / KEY_PSF, key_e=KEY_PSF, name=name, color=color,
                                      title=title, tooltips=plots.RESIDUAL_TOOLTIPS)
            return _no_chip(_dmap(draw, **self._refs(f, "psf_model", "whisker_scale", "chips")), f)

        def against_mag(psf_model):
            held = self.residuals(psf_model)[1]
            mag = held["mag"] if "mag" in held.colnames else np.full(len(held), np.nan)
            return plots.residual_scatter(mag, held["de1"], held["de2"], xlabel="magnitude (catalogue mag)",
                                          title="Held-out residuals against magnitude", name="residual_mag")

        def against_order(psf_model):
            return plots.order_curve(self.order_scan(), title="Residuals against PSF fit order",
                                     name="residual_order")
        return pn.Column(
            _markdown("Quality of the PSF fit: star minus model ellipticity for the stars in the fit and for "
                      "stars held out of it (5-fold cross-validation), against magnitude and fit order."),
            pn.FlexBox(residual_whiskers(0, "residual_fit", "Residuals star - model, fitted stars", plots.PALETTE[1]),
                       residual_whiskers(1, "residual_heldout", "Residuals star - model, held out (5-fold)",
                                         plots.PALETTE[4]),
                       _dmap(against_mag, psf_model=f.param.psf_model),
                       _dmap(against_order, psf_model=f.param.psf_model), sizing_mode="stretch_width"))

    def _tab_profiles(self):
        f = self.feeds["profiles"]

        def curves(stars, model_psf, distortion_grid, radial_bins, chips):
            return self.inst_curves(radial_bins, chips)
        return pn.Column(
            _markdown("Rotated ellipticity about each chip centre (e1r > 0 radial, < 0 tangential; e2r > 0 "
                      "anti-clockwise swirl), averaged over the chips: star fields (solid), model PSF per focus "
                      "(dashed), camera distortion (dot-dash). Error bars: standard error of the mean per bin."),
            empty.instead(pn.FlexBox(*self._profile_pair(curves, "fig:inst", "inst",
                                                         **self._refs(f, "stars", "model_psf", "distortion_grid",
                                                                      "radial_bins", "chips")),
                                     sizing_mode="stretch_width"), empty.no_chip, chips=f.param.chips))

    _SUBSAMPLE = ("galaxies", "radial_bins", "chips", "small_range", "large_min_figures", "e_max")

    def _subsample_selector(self):
        return pn.widgets.RadioButtonGroup.from_param(
            self.state.param.subsample, button_type="primary", button_style="outline", css_classes=["ctl-subsample"])

    def _tab_galaxies(self):
        f = self.feeds["galaxies"]

        def curves(galaxies, radial_bins, chips, small_range, large_min_figures, e_max, subsample):
            return self.galaxy_curves(subsample, radial_bins, chips, small_range, large_min_figures, e_max)

        def title(subsample, **values):
            return f"fig:er_{subsample}: {subsample} galaxies (raw)"
        return pn.Column(_markdown(
            "Raw galaxy profiles per size subsample (small: d' in the small range; large: d' above the figures' "
            "bound), with the combined stars (the d → 0 limit), the camera distortion (d → ∞) and the "
            "simplified model eq:comb for the same galaxies."), self._subsample_selector(),
            empty.instead(pn.FlexBox(*self._profile_pair(curves, title, "er",
                                                         **self._refs(f, *self._SUBSAMPLE, "subsample")),
                                     sizing_mode="stretch_width"), empty.no_chip, chips=f.param.chips))

    def _tab_corrections(self):
        f = self.feeds["corrections"]

        def curves(galaxies, radial_bins, chips, small_range, large_min_figures, e_max, stages, subsample):
            return self.correction_curves(subsample, radial_bins, chips, small_range, large_min_figures, e_max,
                                          stages)

        def title(subsample, **values):
            return f"fig:correction_{subsample}: {subsample} galaxies"
        return pn.Column(_markdown(
            "Galaxy profiles at each correction stage (d: camera distortion, a: PSF anisotropy, i: isotropic "
            "PSF). Error bars on the last stage shown; the others are similar."), self._subsample_selector(),
            empty.instead(pn.FlexBox(*self._profile_pair(curves, title, "corr",
                                                         **self._refs(f, *self._SUBSAMPLE, "stages", "subsample")),
                                     sizing_mode="stretch_width"),
                          lambda chips, stages: empty.first(empty.no_chip(chips), empty.no_stage(stages)),
                          **self._refs(f, "chips", "stages")))

    def _tab_table(self):
        f = self.feeds["table"]
        table = pn.widgets.Tabulator(pn.bind(views.stats_frame, f.param.stats), disabled=True, show_index=False,
                                     sizing_mode="stretch_width", name="stats_table")
        ecsv = pn.widgets.FileDownload(callback=lambda: _text_io(views.stats_ecsv(self.result.stats)),
                                       filename="stats.ecsv", label="Download ECSV", button_type="primary")
        latex = pn.widgets.FileDownload(callback=lambda: _text_io(views.stats_latex(self.result.stats)),
                                        filename="stats.tex", label="Download LaTeX", button_type="primary")
        return pn.Column(_markdown(
            "tab:stats: chip-averaged ellipticities per sample and correction stage (d: camera distortion, a: "
            "PSF anisotropy, i: isotropic PSF), over the chips chosen; errors are standard errors of the mean "
            "over objects; σ_e² = ⟨e²⟩/2. Large galaxies here use the table's d' bound."),
            pn.Row(ecsv, latex), table)

    def _tab_validity(self):
        f = self.feeds["validity"]
        # omega_min too: the simulation's galaxy weight is max(omega_min, d)
        refs = self._refs(f, "psf_model", "validity_psf", "omega_star", "method", "omega_min")

        def panel(draw):
            return _dmap(lambda psf_model, validity_psf, omega_star, method, omega_min: draw(
                self.validity(psf_model, validity_psf, omega_star, method, omega_min)), **refs)
        note = ("" if views.optics_available() else
                " GalSim is not installed, so the Gaussian PSF is used instead of the optics model.")
        return pn.Column(
            _markdown("The validity simulation (section \"validity\"): noiseless elliptical Gaussian galaxies "
                      "convolved with the PSF at chip 2, pixel (100, 100), 10x oversampled, measured with "
                      "ω = max(ω_min, d), corrected, and compared with the true weighted ellipticity; "
                      "Δe = Δe(0) + f(e) ê (eq:error_model), h = [f' + f/e]/2 (eq:delta_delta_e). "
                      "The first view of a new setting takes a few seconds. With the exact method (pixels "
                      "deconvolved, no moment corrections) this view shows the improved moment chain." + note),
            self._busy_link(pn.widgets.RadioButtonGroup.from_param(self.state.param.validity_psf,
                                                                   button_type="primary", button_style="outline"),
                            "validity_psf"),
            pn.FlexBox(
                panel(lambda t: plots.validity_constant(t, title="fig:errors (a): constant term Δe(0)",
                                                        name="errors_a")),
                panel(lambda t: plots.validity_panel(t, "f", title="fig:errors (b): radial term f(e)",
                                                     name="errors_b", ylabel="f(e)")),
                panel(lambda t: plots.validity_panel(t, "h_delta", title="fig:errors (c): h(e) δe, δe = 0.05",
                                                     name="errors_c", ylabel="h(e) δe")), sizing_mode="stretch_width"))

    def _tab_shear(self):
        f = self.feeds["shear"]

        def draw(shear):
            return plots.shear_comparison(shear, title="Recovered shear per chip against the input shear",
                                          name="shear")

        def caption(shear):
            truth = ("Input shear from the simulation's truth table." if "gamma1_true" in shear.colnames
                     else "")
            fit = shear.meta.get("truth_fit")  # computed with the shear table (Pipeline.shear_table)
            if fit is not None:
                truth += (f" χ² = {fit['chi2']:.1f} for {fit['dof']} dof; fit γ_rec = (1 + m) γ_true + c: "
                          f"m = {fit['m']:+.3f} ± {fit['m_err']:.3f}, c₁ = {fit['c1']:+.4f} ± "
                          f"{fit['c1_err']:.4f}, c₂ = {fit['c2']:+.4f} ± {fit['c2_err']:.4f}.")
            elif "truth_fit_error" in shear.meta:
                truth += f" No fit against the input: {literal(shear.meta['truth_fit_error'])}."
            sample = literal(shear.meta.get("sample", "the galaxies"))
            return _markdown(f"Shear from {sample}; 1σ errors. {truth}")
        table = pn.widgets.Tabulator(pn.bind(lambda shear: shear.to_pandas(), f.param.shear), disabled=True,
                                     show_index=False, sizing_mode="stretch_width", height=300)
        return pn.Column(pn.bind(caption, f.param.shear),
                         empty.instead(_dmap(draw, shear=f.param.shear),
                                       lambda shear: empty.first(empty.no_shear(shear), empty.no_truth(shear)),
                                       width=520, shear=f.param.shear),
                         table)

    def _tab_teaching(self):
        f = self.feeds["teaching"]

        def rotate(e1r, e2r, angle):  # chip-frame e from rotated e: e = R(2 phi) e^r
            return rotate_spinor(e1r, e2r, 2, -np.asarray(angle))
        patterns = pn.Row(*[pn.pane.HoloViews(plots.e_rotate_pattern(a, b, title=t, rotate=rotate, name=f"e_rotate_{i}"))
                            for i, (a, b, t) in enumerate( ((0.4, 0, "e1r > 0: radial"), (-0.4, 0, "e1r < 0: tangential"),
                                            (0, 0.4, "e2r > 0: anti-clockwise"), (0, -0.4, "e2r < 0: clockwise")))])
        names = ["wi_d", "wi_e1", "wi_e2", "wi_g", "wi_pe1", "wi_pe2", "wi_gamma1", "wi_gamma2", "wi_camera"]
        controls = pn.Param(self.state, parameters=names, show_name=False, width=300,
                            widgets={n: pn.widgets.FloatSlider for n in names if n != "wi_camera"})
        refs = dict(d=f.param.wi_d, e1=f.param.wi_e1, e2=f.param.wi_e2, g=f.param.wi_g, pe1=f.param.wi_pe1,
                    pe2=f.param.wi_pe2, gamma1=f.param.wi_gamma1, gamma2=f.param.wi_gamma2,
                    camera=f.param.wi_camera, omega_star=f.param.omega_star, method=f.param.method)

        def image(**values):
            out = self.what_if(**values)
            return plots.whatif_image(out["image"], name="whatif_image",
                                      title=f"Rendered galaxy: d' = {out['dprime']:.2f} px, ω = {out['omega']:.2f} px")

        def stages(**values):
            return plots.whatif_stages(self.what_if(**values)["stages"], name="whatif_stages",
                                       title="e per stage: measured, exact, eq:comb")
        numbers = pn.widgets.Tabulator(pn.bind(lambda **v: self.what_if(**v)["stages"].to_pandas().round(5), **refs),
                                       disabled=True, show_index=False, sizing_mode="stretch_width")
        return pn.Column(
            _markdown("### What e1r and e2r mean (fig:e_rotate)\nThe rotated ellipticity is the ellipticity in "
                      "axes turned to point away from the chip centre."), patterns,
            _markdown("### What if?\nA Gaussian galaxy, lensed by the shear, convolved with a Gaussian PSF, "
                      "distorted by the camera (optional), then measured and corrected by ksbcore at each stage. "
                      "*Exact*: the weighted ellipticity the stage should leave (closed form for Gaussians); "
                      "*eq:comb*: the paper's simplified unweighted model. The stages are the moment chain's "
                      "(with the exact method, the improved chain's)."),
            pn.Row(controls, pn.Column(_dmap(image, **refs), _dmap(stages, **refs))), numbers)


def _text_io(text):
    return io.BytesIO(text.encode())
