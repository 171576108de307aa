"""What each tab's plots see: a :class:`Feed` per tab, a copy of the
dashboard's result pieces and controls updated only while the tab is on show
(see :mod:`dashboard.viewer`)."""

import param

from .state import DashboardState
from .tabs import PIECES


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


for _name in PIECES:
    Feed.param.add_parameter(_name, param.Parameter(default=None))


for _name, _parameter in DashboardState.param.objects("existing").items():
    if _name != "name":
        Feed.param.add_parameter(_name, param.Parameter(default=_parameter.default))
