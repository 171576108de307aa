"""One way to keep a view in step with parameters: draw it now, and again on every change."""

import panel as pn

__all__ = ["follow"]


def follow(function, **references):
    """Call ``function(**values)`` with the current values of ``references`` (bound
    parameters, e.g. ``feed.param.chips``) now, and again whenever one of them changes."""
    function(**{k: getattr(ref.owner, ref.name) for k, ref in references.items()})
    pn.bind(function, watch=True, **references)
