"""The story: the paper step by step, one screen a step.

Camera distortion, the stars, the PSF model, small against large galaxies, the
corrections, the shear: each :class:`Step` is one screen with one live figure
(drawn by the same builders as the other tabs, on this data set and these
controls) and a short text tying it to the paper (Rhodes, Refregier & Groth
2000: sections and figures by number and label).  Previous and Next move
through the steps; the step is the state's ``story_step``, so it is kept in the
URL and a link opens on it.  The figures' names start ``story_`` (tests find
them by name).
"""

import dataclasses
from collections.abc import Callable

import panel as pn

from ksbcore.products import stage_subsamples
from ksbcore.selection import used_for_psf

from .. import empty, plots, views
from .base import Tab
from .corrections import curves as correction_curves
from .galaxies import SUBSAMPLE, SUBSAMPLE_CONTROLS
from .galaxies import curves as galaxy_curves
from .helpers import (KEY_PSF, KEY_SMALL, WHISKER_WIDTH, dmap, markdown, profile_pair, refs, subsample_selector,
                      whisker_plot)


@dataclasses.dataclass(frozen=True)
class Step:
    """One screen of the story: its ``title``, its ``text`` (Markdown, ours: tied to
    the paper), the Bokeh name of its ``figure`` and ``build(context)``, which returns
    the live figure (or the message shown in its place)."""

    title: str
    text: str
    figure: str
    build: Callable


def _distortion(context):
    f = context.feed

    plot = whisker_plot(context, "story_wf_shear",
                        lambda distortion_grid: (distortion_grid, "Camera distortion e^φ = 2γ, per chip (fig:wf_shear)"),
                        refs(f, "distortion_grid"), key_e=KEY_SMALL, color="#000000")
    return empty.instead(plot,
                         lambda chips, distortion: empty.first(empty.no_distortion(distortion), empty.no_chip(chips)),
                         width=WHISKER_WIDTH, **refs(f, "chips", "distortion"))


def _stars(context):
    f = context.feed
    fields = [spec.name for spec in context.dataset.of_kind("stars")]
    field = fields[0] if fields else None

    def draw(stars):
        table = stars.get(field) if field is not None else None
        if table is not None:  # the stars the PSF model uses, as the paper's figure
            table = table[used_for_psf(table)]
        return table, f"Stars of {field}, raw, weighted with ω* (fig:m4ellipt)"
    plot = whisker_plot(context, "story_stars", draw, refs(f, "stars"), key_e=KEY_PSF, color=plots.PALETTE[0])
    return empty.instead(plot, empty.no_chip,
                         width=WHISKER_WIDTH, chips=f.param.chips)


def _psf_model(context):
    f = context.feed

    def draw(psf_grid, fit_order):
        return psf_grid, f"The PSF model: a polynomial of order {fit_order} per chip (fig:m4sm)"
    plot = whisker_plot(context, "story_psf_fit", draw, refs(f, "psf_grid", "fit_order"), key_e=KEY_PSF,
                        color=plots.PALETTE[2])
    return empty.instead(plot, empty.no_chip,
                         width=WHISKER_WIDTH, chips=f.param.chips)


def _sizes(context):
    f = context.feed

    def draw(galaxies, radial_bins, chips, small_range, large_min_figures, e_max):
        settings = (radial_bins, chips, small_range, large_min_figures, e_max)
        small, large = (galaxy_curves(context, sample, *settings) for sample in ("small", "large"))
        # the two sizes, then the limits between them: the stars (d -> 0) and the camera (d -> inf)
        return [small[0], {**large[0], "color": plots.PALETTE[1]}, small[1], small[2]]
    figure = profile_pair(context, draw, "Small and large galaxies, raw (fig:er_small, fig:er_large)", "story_sizes",
                          **refs(f, *SUBSAMPLE))[0]
    return empty.instead(figure, empty.no_chip, chips=f.param.chips)


def _corrections(context):
    f = context.feed

    def draw(galaxies, radial_bins, chips, small_range, large_min_figures, e_max, subsample):
        return correction_curves(context, subsample, radial_bins, chips, small_range, large_min_figures, e_max,
                                  tuple(views.STAGE_SUFFIX))

    def title(subsample, **values):
        return f"{subsample.capitalize()} galaxies at each correction stage (fig:correction_{subsample})"
    figure = profile_pair(context, draw, title, "story_corr", **refs(f, *SUBSAMPLE, "subsample"))[0]

    def message(chips, **values):
        return empty.first(empty.no_chip(chips), no_galaxies(**values))
    return pn.Column(subsample_selector(context), empty.instead(
        figure, message, **refs(f, "chips", "galaxies", "subsample", "small_range", "large_min_figures", "e_max")))


def no_galaxies(galaxies, subsample, small_range, large_min_figures, e_max):
    """Message when the subsample shown has no galaxy (e.g. no small ones in a data set)."""
    masks = stage_subsamples(galaxies, small_range=small_range, large_min=large_min_figures, e_max=e_max)
    if masks[subsample].any():
        return ""
    return f"No {subsample} galaxies pass the cuts in this data set: choose the other subsample above."


def _shear(context):
    f = context.feed

    def draw(shear):
        return plots.shear_comparison(shear, title="Recovered against input shear, per pointing and chip",
                                      name="story_shear")
    return empty.instead(dmap(draw, shear=f.param.shear),
                         lambda shear: empty.first(empty.no_shear(shear), empty.no_truth(shear)),
                         width=520, shear=f.param.shear)


#: The paper's story in the order it tells it.
STEPS = (
    Step("Camera distortion",
         "The camera maps the sky onto the chips with a small distortion φ_ij (§4.1, eq:phi_def), which "
         "shears every source by the same amount: a round source comes out with the ellipticity "
         "e^φ = 2γ (§4.5, eq:epsilon_phi). For WFPC2 the pattern is radial about each chip's centre and "
         "grows towards the corners (§8.1 \"Camera Distortion\", Figure 3 = fig:wf_shear). It is small, "
         "|e^φ| below 0.01, but as large as the lensing signal sought.",
         "story_wf_shear", _distortion),
    Step("The stars",
         "Stars are point sources, so their shapes are the PSF's (§5.6 \"Measurement of the PSF with "
         "Stars\"). The paper measures the stars of two globular clusters, M4 and NGC 6572, with a Gaussian "
         "weight of ω* = 2 px (Figures 8 and 9 = fig:m4ellipt, fig:ngc6572). The PSF is elliptical by a few "
         "per cent, in a pattern that changes across each chip.",
         "story_stars", _stars),
    Step("The PSF model",
         "The star moments, corrected for their weight (eq:pij_correction) and the camera "
         "(eq:jij_dcorrection), are fitted across each chip by a polynomial, which gives the PSF at every "
         "galaxy (§8.2 \"Point-Spread Function\", Figure 10 = fig:m4sm). Its radius g (eq:pij_decomp) is "
         "about 0.89 px.",
         "story_psf_fit", _psf_model),
    Step("Small and large galaxies",
         "How much a galaxy takes of the PSF depends on its size: small galaxies (1 < d' < 1.5 px) follow "
         "the stars, large ones the camera distortion alone, as the simple model eq:comb predicts (§6; "
         "§8.3 \"Survey Strip\", Figures 11 and 12 = fig:er_small, fig:er_large). The profile is the rotated "
         "ellipticity e1r against the radius from the chip centre (> 0 radial, < 0 tangential; "
         "fig:e_rotate).",
         "story_sizes_e1r", _sizes),
    Step("The corrections",
         "The moments are corrected in turn for the camera (d: eq:jij_dcorrection), the PSF's anisotropy "
         "(a: eq:jij_acorrection) and its isotropic part (i: eq:jij_icorrection), §4.2 and §5.2-5.4. The "
         "camera's correction makes the profile more tangential, the PSF's removes the tangential pattern, "
         "and the corrected profile is consistent with zero (§8.3, Figures 13 and 14 = "
         "fig:correction_small, fig:correction_large). The buttons above the figure choose the subsample.",
         "story_corr_e1r", _corrections),
    Step("The shear",
         "The shear is the mean corrected ellipticity divided by the shear susceptibility G "
         "(§4.4 \"Measurement of the Shear\", eq:epsilon_gamma, eq:gamma_epsilon). On this simulated data "
         "set the input shear is known: each point is one pointing and chip, recovered against input, "
         "with 1σ errors; on the diagonal the recovery is perfect.",
         "story_shear", _shear),
)


def build(context):
    state, f = context.state, context.feed
    count = len(STEPS)
    # a step's screen is built the first time it is shown and then kept, hidden while another
    # is on show: its figure stays the same Bokeh model (re-adding a screen would draw a second)
    screens = {}
    heading = pn.pane.Markdown("", sizing_mode="stretch_width", css_classes=["story-heading"])
    previous = pn.widgets.Button(label="◀ Previous", color="primary", variant="outline",
                                 css_classes=["story-previous"], width=140)
    following = pn.widgets.Button(label="Next ▶", color="primary", css_classes=["story-next"], width=140)
    body = pn.Column(sizing_mode="stretch_width")

    def show(number):
        step = STEPS[number - 1]
        if number not in screens:
            screens[number] = pn.Column(markdown(step.text, css_classes=["story-text"]), step.build(context),
                                        sizing_mode="stretch_width")
            body.append(screens[number])
        for shown, screen in screens.items():
            screen.visible = shown == number
        heading.object = f"### Step {number} of {count}: {step.title}"
        previous.disabled, following.disabled = number == 1, number == count

    previous.on_click(lambda event: setattr(state, "story_step", max(1, state.story_step - 1)))
    following.on_click(lambda event: setattr(state, "story_step", min(count, state.story_step + 1)))
    f.param.watch(lambda event: show(event.new), "story_step")
    show(f.story_step)
    return pn.Column(markdown("The paper's story, one step a screen (Rhodes, Refregier & Groth 2000). Each figure "
                              "is live: the sidebar's controls change it."),
                     pn.Row(previous, following, heading, sizing_mode="stretch_width"), body)


TAB = Tab(name="story", title="Story", build=build,
          pieces=("distortion_grid", "stars", "psf_grid", "galaxies", "shear"),
          controls=("story_step", *SUBSAMPLE_CONTROLS, "noise_bias", "whisker_scale", "shear_sample"))
