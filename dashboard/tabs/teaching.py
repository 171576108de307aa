"""Teaching: what e1r and e2r mean (fig:e_rotate), and a what-if galaxy taken through
every correction stage."""

import panel as pn

from ksbcore.cache import LRUCache
from ksbcore.instrument import DISTORTION_NONE
from ksbcore.shapes import ellipticity_from_rotated
from ksbcore.vocabulary import moment_chain
from ksbcore.whatif import what_if as what_if_galaxy

from .. import plots
from ..bound import follow
from ..figures import WhatIfImage, WhatIfStages
from .base import Tab
from .helpers import markdown, table

#: The what-if controls (state parameters), in the order shown.
WHAT_IF = ("wi_d", "wi_e1", "wi_e2", "wi_g", "wi_pe1", "wi_pe2", "wi_gamma1", "wi_gamma2", "wi_camera")


#: :func:`what_if_of`'s arguments: the state parameter each is read from (the tab's plots are
#: bound to the feed's, the warm-up reads the state's).
ARGUMENTS = {"d": "wi_d", "e1": "wi_e1", "e2": "wi_e2", "g": "wi_g", "pe1": "wi_pe1", "pe2": "wi_pe2",
             "gamma1": "wi_gamma1", "gamma2": "wi_gamma2", "camera": "wi_camera", "omega_star": "omega_star",
             "method": "method"}
#: What-if galaxies kept per process (every session's, and the warm-up's defaults).
_WHAT_IFS = LRUCache(32)


def what_if(context, *values, **named):
    """:func:`what_if_of` the data set's instrument and the controls' galaxy."""
    return what_if_of(context.instrument, *values, **named)


def what_if_of(instrument, d, e1, e2, g, pe1, pe2, gamma1, gamma2, camera, omega_star, method):
    """:func:`ksbcore.whatif.what_if` of a galaxy, kept per process (the image, the stage table
    and the shear share it); the camera distortion is the instrument's default solution at its
    reference position (:meth:`ksbcore.instrument.Instrument.reference_position`)."""
    def make():
        chip, x, y = instrument.reference_position()
        solution = instrument.default_distortion
        phi = (instrument.distortion_matrix(chip, [x], [y], solution)[0]
               if camera and solution != DISTORTION_NONE else None)
        return what_if_galaxy(d, (e1, e2), g, (pe1, pe2), (gamma1, gamma2), phi=phi, omega_star=omega_star,
                              method=moment_chain(method))
    key = (instrument.name, d, e1, e2, g, pe1, pe2, gamma1, gamma2, camera, omega_star, method)
    return _WHAT_IFS.get(key, make)


def warm(result, state):
    """The what-if galaxy of these settings (:attr:`Tab.warm`)."""
    what_if_of(result.instrument, **{arg: getattr(state, name) for arg, name in ARGUMENTS.items()})


def shear_summary(out):
    """The what-if galaxy's final shear estimate against the input, in words (Markdown)."""
    alone, ring, exact = out["shear"]
    ring_name = ring["estimate"]
    return (f"**Final shear estimate** γ = ⟨e⟩ / G (eq:gamma_epsilon; G, the shear susceptibility of "
            f"eq:epsilon_gamma, is {ring['G']:.3f}), from this galaxy and the same galaxy turned through a "
            f"{ring_name} (their intrinsic shapes average out): "
            f"**γ = ({ring['gamma1']:+.4f}, {ring['gamma2']:+.4f})** against the input "
            f"({ring['gamma1_input']:+.4f}, {ring['gamma2_input']:+.4f}): error "
            f"({ring['gamma1_error']:+.4f}, {ring['gamma2_error']:+.4f}). "
            f"With perfect corrections (the exact moments) the same estimator gives "
            f"({exact['gamma1']:+.4f}, {exact['gamma2']:+.4f}): the rest of the error is the estimator's, first "
            f"order in the shear. This galaxy alone gives e / G = ({alone['gamma1']:+.4f}, {alone['gamma2']:+.4f}), "
            f"which holds its own intrinsic shape: one galaxy does not measure a shear.")


def breakdown_alert(out):
    """The breakdown flag (``MOMENT_BREAKDOWN``, :mod:`ksbcore.resolution`) in words: a warning
    where the moment corrections break down, a note that they hold otherwise."""
    kind = "danger" if out["breakdown"] else "success"
    head = "MOMENT_BREAKDOWN: " if out["breakdown"] else ""
    return pn.pane.Alert(f"{head}{out['explanation']} (resolution R = {out['resolution']:.3f})",
                         alert_type=kind, sizing_mode="stretch_width", css_classes=["whatif-breakdown"])


def build(context):
    f = context.feed
    shape = context.instrument.chip_shape(context.instrument.science_chips[0])
    patterns = pn.FlexBox(*[pn.pane.Bokeh(plots.e_rotate_pattern(a, b, title=t, rotate=ellipticity_from_rotated,
                                                                 chip_shape=shape, name=f"e_rotate_{i}"))
                        for i, (a, b, t) in enumerate(((0.4, 0, "e1r > 0: radial"), (-0.4, 0, "e1r < 0: tangential"),
                                                       (0, 0.4, "e2r > 0: anti-clockwise"),
                                                       (0, -0.4, "e2r < 0: clockwise")))],
                          sizing_mode="stretch_width")
    controls = pn.Param(context.state, parameters=list(WHAT_IF), show_name=False, width=300,
                        widgets={n: pn.widgets.FloatSlider for n in WHAT_IF if n != "wi_camera"})
    bound = {arg: f.param[name] for arg, name in ARGUMENTS.items()}

    image, stages = WhatIfImage(name="whatif_image"), WhatIfStages(name="whatif_stages")

    def draw(**values):
        out = what_if(context, **values)
        image.update(out["image"], f"Rendered galaxy: d' = {out['dprime']:.2f} px, ω = {out['omega']:.2f} px")
        stages.update(out["stages"], "e per stage: measured, exact, eq:comb")
    follow(draw, **bound)
    summary = pn.Column(pn.bind(lambda **v: breakdown_alert(what_if(context, **v)), **bound),
                        pn.bind(lambda **v: markdown(shear_summary(what_if(context, **v)),
                                                     css_classes=["whatif-shear"]), **bound),
                        sizing_mode="stretch_width")
    numbers = table(pn.bind(lambda **v: what_if(context, **v)["stages"].to_pandas().round(5), **bound))
    return pn.Column(
        markdown("### What e1r and e2r mean (fig:e_rotate)\nThe rotated ellipticity is the ellipticity in "
                 "axes turned to point away from the chip centre."), patterns,
        markdown("### What if?\nA Gaussian galaxy, lensed by the shear, convolved with a Gaussian PSF, "
                 "distorted by the camera (optional), then measured and corrected by ksbcore at each stage. "
                 "*Exact*: the weighted ellipticity the stage should leave (closed form for Gaussians); "
                 "*eq:comb*: the paper's simplified unweighted model. The stages are the moment chain's "
                 "(with the exact method, the improved chain's)."),
        # wraps on a narrow window: the controls above the plots rather than the plots cut off
        pn.FlexBox(controls, pn.pane.Bokeh(image.figure), pn.pane.Bokeh(stages.figure), sizing_mode="stretch_width"),
        summary,
        numbers)


TAB = Tab(name="teaching", title="Teaching", build=build, pieces=(), warm=warm,
          controls=("omega_star", "method", *WHAT_IF))
