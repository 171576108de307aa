"""What each tab's plots see: a :class:`Feed` per tab, a copy of the
dashboard's result pieces and controls updated only while the tab is on show
(see :mod:`dashboard.viewer`)."""

import param

from .state import DashboardState


def same(a, b):
    """Is ``b`` the value ``a`` already is (so a feed need not be told)?"""
    if a is b:
        return True
    if isinstance(a, (str, int, float, bool, tuple, list, type(None))) and type(a) is type(b):
        return a == b
    return False


class Feed(param.Parameterized):
    """What one tab's plots see: a copy of the dashboard's result and controls,
    updated only while the tab is on show, so hidden tabs cost nothing."""

    result = param.Parameter(default=None)
    inspect = param.Parameter(default=None)


#: Result pieces a plot may depend on (feed parameter: Result attribute); the
#: pipeline caches each on the parameters it needs, so e.g. a new e_max leaves
#: ``stars`` the same object and the star plots are not redrawn.
PIECES = {"distortion_grid": "distortion", "stars": "stars", "psf_grid": "psf_grid", "model_psf": "model_psf",
          "galaxies": "galaxies", "psf_model": "psf_model", "stats": "stats", "shear": "shear"}
#: The pieces each tab shows: only these are computed while it is on show.
TAB_PIECES = {
    "distortion": ("distortion_grid",), "psf": ("stars", "psf_grid", "model_psf", "psf_model"),
    "psf_qa": ("psf_model",), "profiles": ("stars", "model_psf", "distortion_grid"),
    "galaxies": ("galaxies", "stars", "distortion_grid"), "corrections": ("galaxies",), "table": ("stats",),
    "validity": ("psf_model",), "shear": ("shear",), "teaching": (),
}
for _name in PIECES:
    Feed.param.add_parameter(_name, param.Parameter(default=None))


for _name, _parameter in DashboardState.param.objects("existing").items():
    if _name != "name":
        Feed.param.add_parameter(_name, param.Parameter(default=_parameter.default))
