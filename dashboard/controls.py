"""The sidebar: one widget per control of :class:`dashboard.state.DashboardState`,
grouped, and the spinner link of the slow ones.

Each widget carries the css class ``ctl-<name>`` (tests find it by that) and
its parameter's label and help (declared once, in :mod:`ksbcore.params` or
:mod:`dashboard.state`).  A pipeline control that does not matter with the
other settings (its declared :attr:`ksbcore.params.Spec.active_if`, e.g. the
noise-bias correction, method ``exact`` only) is disabled, with a note under
it that says what it needs.
"""

import panel as pn

from ksbcore import params as kp

from . import tabs
from .session import until_closed
from .state import EXPENSIVE, MIRRORED
from .text import literal

#: Controls whose change shows the loading spinner at once (:func:`busy_link`):
#: those that re-measure or re-fit, and the validity simulation's PSF.
SPINNER_CONTROLS = (*EXPENSIVE, "validity_psf")
_SHOW_LOADING_JS = f"""
const extra = ['pn-loading', 'pn-{pn.config.loading_spinner}'];
target.css_classes = [...target.css_classes.filter((c) => !extra.includes(c)), ...extra];
"""

# Plain sliders: one Bokeh model each (the "editable" ones are five), so a session is cheaper.
_SLIDER, _BUTTONS = pn.widgets.FloatSlider, pn.widgets.RadioButtonGroup
#: The widget of each sidebar control.
WIDGETS = {"star_field": pn.widgets.Select, "omega_star": _SLIDER, "fit_order": pn.widgets.IntSlider,
           "method": _BUTTONS, "noise_bias": _BUTTONS, "distortion": pn.widgets.Select, "weight_rule": _BUTTONS,
           "omega_min": _SLIDER, "omega_fixed": _SLIDER, "small_range": pn.widgets.RangeSlider,
           "large_min": _SLIDER, "large_min_figures": _SLIDER, "e_max": _SLIDER,
           "stages": pn.widgets.CheckButtonGroup, "chips": pn.widgets.CheckButtonGroup,
           "radial_bins": pn.widgets.IntSlider, "whisker_scale": _SLIDER}
#: Button groups whose choices are too long to sit side by side in the sidebar: one per line.
STACKED = frozenset({"noise_bias"})
#: The sidebar's cards: (title, control names).
GROUPS = (("PSF from stars", ("star_field", "omega_star", "fit_order", "method", "noise_bias", "distortion")),
          ("Galaxies", ("weight_rule", "omega_min", "omega_fixed", "small_range", "large_min",
                        "large_min_figures", "e_max")),
          ("Display", ("stages", "chips", "radial_bins", "whisker_scale")))


def busy_link(widget, name, spinner):
    """Show the loading indicator (``spinner``, pinned to the top right of the
    window) the moment the widget changes, in the browser: a server
    callback cannot show it before its own work is done.  The
    recomputation clears it when the plots are updated.  (Marking the
    whole page as loading instead costs BokehJS a re-layout of every plot.)

    Only the slow controls (:data:`SPINNER_CONTROLS`, by the name of
    their parameter) get it: the others update the page in ~0.2 s, and
    showing and clearing the spinner would add ~90 ms of browser work to
    that."""
    if name in SPINNER_CONTROLS:
        until_closed(widget.jslink(spinner, code={"value": _SHOW_LOADING_JS}))
    return widget


def control(state, name, kind, spinner):
    """A widget for one state parameter (css class ``ctl-<name>`` for tests), with its
    label (which carries the unit) and its one-line help (the parameter's ``doc``,
    declared once in :mod:`ksbcore.params` or :mod:`dashboard.state`): the widget's own
    tooltip where it has one, else a help icon beside it.

    Returns
    -------
    layout, widget
        What the sidebar shows, and the widget itself.
    """
    p = state.param[name]
    kwargs = dict(css_classes=[f"ctl-{name}"], sizing_mode="stretch_width")
    if "description" in kind.param:  # a tooltip where the widget has one (sliders do not)
        kwargs["description"] = p.doc
    if kind in (pn.widgets.RadioButtonGroup, pn.widgets.CheckButtonGroup):
        kwargs["orientation"] = "vertical" if name in STACKED else "horizontal"
        widget = busy_link(kind.from_param(p, button_type="primary", button_style="outline", **kwargs), name, spinner)
        label = pn.Row(pn.pane.HTML(f"<span style='font-size: 0.9em'>{p.label}</span>", margin=(5, 0, -8, 10)),
                       pn.widgets.TooltipIcon(value=p.doc, margin=(5, 0, -8, 4)))
        return pn.Column(label, widget, sizing_mode="stretch_width"), widget
    widget = busy_link(kind.from_param(p, **kwargs), name, spinner)
    if "description" in kind.param:
        return widget, widget
    return pn.Row(widget, pn.widgets.TooltipIcon(value=p.doc, margin=(20, 4, 0, 0)), sizing_mode="stretch_width"), widget


#: css class of the sidebar's note on the controls of the tab in view (tests find it by this).
NOTE_CLASS = "controls-note"
#: css class of the note under a control that does not matter with the other settings (and
#: ``<INACTIVE_CLASS>-<name>`` for that control's).
INACTIVE_CLASS = "control-inactive"


def inactive_notes(state, widgets):
    """Disable each control whose pipeline parameter does not matter with the other settings
    (:attr:`ksbcore.params.Spec.active_if`, as :meth:`ksbcore.params.Params.is_active` decides
    for the pipeline) and say why under it; kept up to date as those settings change.

    Returns
    -------
    dict
        Control name -> its note (a Markdown pane, empty while the control matters).
    """
    conditions = {n: kp.spec(n).active_if for n in widgets if n in MIRRORED and kp.spec(n).active_if}
    notes = {n: pn.pane.Markdown("", css_classes=[INACTIVE_CLASS, f"{INACTIVE_CLASS}-{n}"], margin=(-6, 10, 0, 10),
                                 sizing_mode="stretch_width", styles={"font-size": "0.85em", "color": "#555555"})
             for n in conditions}

    def follow(*_):
        for n, (other, value) in conditions.items():
            current = getattr(state, other)
            widgets[n].disabled = current != value
            notes[n].object = ("" if current == value else
                               f"{literal(kp.spec(n).label)}: only with {literal(kp.spec(other).label.lower())} "
                               f"{literal(repr(value))} (now {literal(repr(current))}).")
            notes[n].visible = current != value
    follow()
    if conditions:
        state.param.watch(follow, sorted({other for other, _ in conditions.values()}))
    return notes


def sidebar(state, spinner):
    """The sidebar: the pipeline and display controls, grouped in cards.

    The controls that change the tab in view (its ``Tab.controls``,
    :mod:`dashboard.tabs`) are shown as usual; the others are greyed out, and
    a note at the top says so.  They stay usable: a setting can be made before
    switching to the tab it changes."""
    shown, widgets = {}, {}
    for names in (names for _, names in GROUPS):
        for n in names:
            shown[n], widgets[n] = control(state, n, WIDGETS[n], spinner)
    note = pn.pane.Markdown("", css_classes=[NOTE_CLASS], sizing_mode="stretch_width", margin=(0, 10),
                            styles={"font-size": "0.9em", "color": "#555555"})

    def follow(view):
        tab = tabs.get(view)
        for n, layout in shown.items():
            layout.styles = {"opacity": "1" if n in tab.controls else "0.4"}
        off = [n for n in widgets if n not in tab.controls]
        note.object = (f"Greyed out: controls that do not change the *{tab.title}* tab." if off else "")
    follow(state.view)
    state.param.watch(lambda event: follow(event.new), "view")
    inactive = inactive_notes(state, widgets)
    cards = [pn.Card(*[item for n in names for item in (shown[n], inactive.get(n)) if item is not None], title=title,
                     sizing_mode="stretch_width", collapsible=True)
             for title, names in GROUPS]
    large, _ = control(state, "presentation", pn.widgets.Checkbox, spinner)  # every tab's: never greyed
    return pn.Column(large, note, *cards, sizing_mode="stretch_width")
