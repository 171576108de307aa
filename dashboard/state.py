"""The dashboard's controls: one ``param.Parameterized`` whose parameters mirror
:class:`ksbcore.params.Params`, plus display-only settings.

Every parameter has a ``label`` (the widget's name) and a ``doc`` (its
tooltip).  The pipeline's are generated from their declaration in
:mod:`ksbcore.params` (label, unit, help, control range, choices) by
:func:`pipeline_parameter`.  :meth:`DashboardState.to_params` builds the
``Params`` the pipeline runs with; :data:`PIPELINE_PARAMETERS` and
:data:`EXPENSIVE` (from the same declarations) say which changes re-run
what.  :meth:`DashboardState.sync_url` keeps every parameter in the page's
URL (:mod:`dashboard.urlstate`), so that a link reproduces the view.
"""

import param

from ksbcore import instrument
from ksbcore import params as kp
from ksbcore.vocabulary import Stage

from . import tabs, urlstate

COMBINED = "combined"
STAGES = tuple(s.title for s in Stage)
#: The tabs' names in tab-bar order (the registry :data:`dashboard.tabs.TABS`).
VIEWS = tabs.names()

#: Params fields with a parameter of the same name here: every one but ``star_fields``
#: (chosen by ``star_field``); those not declared in the class are generated from
#: their declaration (:func:`pipeline_parameter`), so a new Params field needs no edit here.
MIRRORED = tuple(name for name in kp.specs() if name != "star_fields")
#: Parameters that change the pipeline's Params (the rest only change the display).
PIPELINE_PARAMETERS = ("star_field", *MIRRORED)
#: Pipeline parameters that re-measure or re-fit (seconds, not milliseconds):
#: the page shows a loading indicator while they recompute.
EXPENSIVE = ("star_field", *(n for n in MIRRORED if kp.spec(n).expensive))


def pipeline_parameter(name, **overrides):
    """A ``param`` parameter for the pipeline parameter ``name``, from its
    declaration (:func:`ksbcore.params.spec`): default, label with unit, help,
    the control range (soft bounds) and step, or the choices."""
    spec = kp.spec(name)
    kwargs = {"default": getattr(kp.Params(), name), "doc": spec.help, "allow_None": spec.allow_none,
              "label": f"{spec.label} ({spec.unit})" if spec.unit else spec.label}
    allowed = spec.allowed()
    if allowed:
        return param.Selector(objects=list(allowed), **{**kwargs, **overrides})
    kwargs["bounds"] = spec.soft_bounds
    if spec.kind == "int":
        return param.Integer(**{**kwargs, **overrides})
    if spec.kind == "floats" and spec.length == 2:
        return param.Range(step=spec.step, **{**kwargs, **overrides})
    return param.Number(step=spec.step, **{**kwargs, **overrides})


class DashboardState(param.Parameterized):
    """What the user has chosen: pipeline parameters and display settings.

    Parameters mirror :class:`ksbcore.pipeline.Params` (same units: pixels);
    ``star_field`` chooses which star fields build the PSF model.
    """

    # --- PSF from stars -------------------------------------------------------
    star_field = param.Selector(default=COMBINED, objects=[COMBINED, "M4", "NGC6572"], label="Star field",
                                doc="Star field(s) whose stars build the PSF model; 'combined' uses every "
                                    "star field, as the paper combines M4 and NGC 6572.")
    omega_star = pipeline_parameter("omega_star")
    fit_order = pipeline_parameter("fit_order")
    method = pipeline_parameter("method")
    distortion = pipeline_parameter("distortion")
    # --- galaxies -------------------------------------------------------------
    weight_rule = pipeline_parameter("weight_rule")
    omega_min = pipeline_parameter("omega_min")
    omega_fixed = pipeline_parameter("omega_fixed")
    small_range = pipeline_parameter("small_range")
    large_min = pipeline_parameter("large_min", label="Large galaxies d' > (px), table",
                                   doc="Lower d' bound of the large galaxies in tab:stats, pixels (paper: 1.5).")
    large_min_figures = param.Number(default=1.2, bounds=(0.5, 4.0), step=0.05,
                                     label="Large galaxies d' > (px), figures",
                                     doc="Lower d' bound of the large galaxies in fig:er_large and "
                                         "fig:correction_large, pixels (paper: 1.2).")
    e_max = pipeline_parameter("e_max", doc="Keep galaxies with |e| below this at the stage plotted (paper: 1).")
    # --- display ----------------------------------------------------------------
    stages = param.ListSelector(default=list(STAGES), objects=list(STAGES), label="Correction stages shown",
                                doc="Stages drawn in the before/after views: raw, d (camera distortion), "
                                    "d,a (+ PSF anisotropy), d,a,i (+ isotropic PSF).")
    subsample = param.Selector(default="small", objects=["small", "large"], label="Galaxy subsample shown",
                               doc="Which size subsample the galaxy and correction profiles show "
                                   "(fig:er_small / fig:er_large, fig:correction_small / _large).")
    # the default instrument's science chips until for_dataset sets the data set's
    chips = param.ListSelector(default=list(kp.Params().chips), objects=list(kp.Params().chips), label="Chips",
                               doc="Chips included in the profiles, statistics and whiskers.")
    radial_bins = pipeline_parameter("radial_bins")
    whisker_scale = param.Number(default=40.0, bounds=(10.0, 200.0), step=5.0, label="Whisker scale (px)",
                                 doc="Length on the plot, WF pixels, of the scale-key whisker (|e| = 0.1 "
                                     "for PSFs and their residuals, 0.01 for the camera distortion).")
    focus = param.Selector(default=None, objects=[], allow_None=True, label="Model PSF focus",
                           doc="Which model-PSF field (focus) the fig:tt whisker view shows.")
    validity_psf = param.Selector(default="optics", objects=["optics", "gaussian"], label="PSF of the simulation",
                                  doc="fig:errors: 'optics' is the instrument's optical PSF at its reference "
                                      "position, as the paper's Tiny Tim PSF (needs GalSim); 'gaussian' a Gaussian "
                                      "with the fitted PSF moments there (the method is exact for it).")
    presentation = param.Boolean(default=False, label="Presentation mode (large type)",
                                 doc="Large type for a projector: the page's text and every figure's title, "
                                     "axis labels, tick labels and legend about 1.5x larger, on every tab.")
    view = param.Selector(default=VIEWS[0], objects=list(VIEWS), label="View",
                          doc="The tab on show (kept in the URL).")
    # --- the story: the paper step by step ---------------------------------------------
    story_step = param.Integer(default=1, bounds=(1, 6), label="Story step",
                               doc="Which screen of the paper's story the Story tab shows (1 to 6).")
    # --- teaching: what-if ----------------------------------------------------------
    wi_d = param.Number(default=1.5, bounds=(0.3, 5.0), step=0.1, label="Galaxy size d (px)",
                        doc="Intrinsic unweighted radius d of the what-if galaxy (eq:d_def), pixels.")
    wi_e1 = param.Number(default=0.0, bounds=(-0.8, 0.8), step=0.05, label="Galaxy e1",
                         doc="Intrinsic ellipticity e1 of the what-if galaxy.")
    wi_e2 = param.Number(default=0.0, bounds=(-0.8, 0.8), step=0.05, label="Galaxy e2",
                         doc="Intrinsic ellipticity e2 of the what-if galaxy.")
    wi_g = param.Number(default=0.9, bounds=(0.3, 3.0), step=0.05, label="PSF size g (px)",
                        doc="Radius g of the what-if Gaussian PSF (eq:pij_decomp), pixels (the paper's WFPC2 "
                            "PSF: ~0.89).")
    wi_pe1 = param.Number(default=0.05, bounds=(-0.3, 0.3), step=0.01, label="PSF e1",
                          doc="Ellipticity e1 of the what-if PSF.")
    wi_pe2 = param.Number(default=0.0, bounds=(-0.3, 0.3), step=0.01, label="PSF e2",
                          doc="Ellipticity e2 of the what-if PSF.")
    wi_gamma1 = param.Number(default=0.05, bounds=(-0.2, 0.2), step=0.01, label="Shear γ1",
                             doc="Lensing shear gamma1 applied to the what-if galaxy before the PSF.")
    wi_gamma2 = param.Number(default=0.0, bounds=(-0.2, 0.2), step=0.01, label="Shear γ2",
                             doc="Lensing shear gamma2 applied to the what-if galaxy before the PSF.")
    wi_camera = param.Boolean(default=True, label="Camera distortion (reference position)",
                              doc="Apply the instrument's camera distortion (its default solution) at its "
                                  "reference position after the PSF, as the validity simulation's PSF position.")

    @classmethod
    def for_dataset(cls, dataset, **values):
        """A state whose choices fit a data set's star and model-PSF fields."""
        state = cls(**values)
        stars = [f.name for f in dataset.of_kind("stars")]
        fields = [COMBINED, *stars] if len(stars) > 1 else stars
        state.param.star_field.objects = fields or [COMBINED]
        if state.star_field not in state.param.star_field.objects:
            state.star_field = state.param.star_field.objects[0]
        camera = instrument.get(dataset.instrument)  # the data set's camera: its chips and distortion solutions
        chips = list(camera.science_chips)
        state.param.chips.objects = chips
        if not set(state.chips) <= set(chips):
            state.chips = chips
        state.param.distortion.objects = [*camera.distortion_solutions, instrument.DISTORTION_NONE]
        if state.distortion not in state.param.distortion.objects:
            state.distortion = camera.default_distortion
        return state

    def set_focus_labels(self, labels):
        """The model-PSF labels the data have (e.g. "-1.5um"), once known."""
        labels = list(labels)
        self.param.focus.objects = labels
        if self.focus not in labels:
            self.focus = labels[0] if labels else None

    def star_fields(self):
        """The star field names the PSF model is built from."""
        if self.star_field == COMBINED:
            return tuple(f for f in self.param.star_field.objects if f != COMBINED)
        return (self.star_field,)

    def to_params(self):
        """The :class:`ksbcore.params.Params` of the current choices."""
        chips = self.chips or list(self.param.chips.objects)  # no chip ticked: all of them, not an empty table
        values = {name: getattr(self, name) for name in MIRRORED}
        return kp.Params(**{**values, "star_fields": self.star_fields(), "chips": sorted(int(c) for c in chips)})

    def url_parameters(self):
        """The parameters kept in the URL (query key = parameter name)."""
        return [name for name in self.param if name != "name"]

    def url_sync(self, location):
        """A :class:`dashboard.urlstate.QuerySync` of every parameter with
        ``location`` (``pn.state.location``); nothing is read or written yet."""
        return urlstate.QuerySync(self, location, self.url_parameters())

    def apply(self, values, sync):
        """Set ``values`` (from :meth:`QuerySync.read`) one by one, so that one
        the declaration refuses costs only itself; the notes of those refused."""
        notes = []
        for name, value in values.items():
            before = getattr(self, name)
            try:
                setattr(self, name, value)
            except Exception as exc:  # param's own check: say it, keep the value in use
                reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                notes.append(urlstate.Note(name, sync.query.get(name, ""), urlstate.serialize(self.param[name], before),
                                           reason))
        return notes

    def sync_url(self, location):
        """Take the controls from ``location``'s query string and keep them
        there; the :class:`dashboard.urlstate.Note` of each value not used as given."""
        sync = self.url_sync(location)
        values, notes, _ = sync.read()
        notes += self.apply(values, sync)
        sync.start()
        return notes


for _name in MIRRORED:  # the Params fields not declared above, from their declaration
    if _name not in DashboardState.param:
        DashboardState.param.add_parameter(_name, pipeline_parameter(_name))
