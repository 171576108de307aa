"""The page's query string and the dashboard's controls, both ways, from the
parameter declarations alone.

:func:`parse` reads each query value by the type of the ``param`` parameter
of the same name (its bounds, step, allowed objects), never by a rule of its
own for one parameter: a value it cannot use becomes a :class:`Note` that
names the parameter, the value and the value used instead, and the other
values are still applied (Panel's own sync drops the whole query on one bad
value).  :func:`serialize` writes a value back, numbers rounded to the
parameter's step so that a link reads ``wi_e1=0.15``, not
``0.1499999999999999``.  :class:`QuerySync` keeps the query string in step
with the controls and keeps keys it does not know.
"""

import dataclasses
import json
import math
from urllib.parse import parse_qsl, urlencode

import panel as pn
import param

#: Characters of a query value quoted in a note (a URL may be 64 KB long).
SHOWN = 40
#: Significant digits kept of a number whose parameter has no step.
DIGITS = 12


@dataclasses.dataclass(frozen=True)
class Note:
    """A query value that could not be used as it is."""

    name: str
    given: str
    used: str
    reason: str

    def __str__(self):
        given = self.given if len(self.given) <= SHOWN else self.given[:SHOWN] + "…"
        return f"{self.name}={given}: {self.reason}; {self.used} is used instead"


class Invalid(ValueError):
    """A value that does not fit its parameter (the message says why)."""


def _decimals(step):
    """Decimal places of a step (0.05 -> 2, 0.25 -> 2, 5.0 -> 0)."""
    text = f"{step:.10f}".rstrip("0")
    return len(text.split(".")[1]) if "." in text else 0


def round_to_step(value, step):
    """``value`` rounded to a multiple of ``step`` (to ``DIGITS`` significant digits without a step)."""
    value = float(value)
    if step:
        return round(round(value / step) * step, _decimals(step))
    return float(f"{value:.{DIGITS}g}") if math.isfinite(value) else value


def _number(raw, integer):
    try:
        value = json.loads(raw) if isinstance(raw, str) else raw
    except ValueError:
        raise Invalid("not a number") from None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise Invalid("not a number")
    if integer and value != int(value):
        raise Invalid("not an integer")
    return int(value) if integer else float(value)


def _clip(p, value, step=None):
    """Round to the step and bring into the bounds; the reason when it moved."""
    lo, hi = p.bounds or (None, None)
    value = round_to_step(value, step) if step is not None or isinstance(value, float) else value
    if lo is not None and value < lo:
        return lo, f"below the lowest allowed value {lo:g}"
    if hi is not None and value > hi:
        return hi, f"above the highest allowed value {hi:g}"
    return value, None


def _list(raw):
    try:
        value = json.loads(raw)
    except ValueError:
        raise Invalid("not a list") from None
    if not isinstance(value, list):
        raise Invalid("not a list")
    return value


def _member(p, item):
    """The allowed object equal to ``item`` (compared as text too: URLs hold text)."""
    for obj in p.objects:
        if obj == item or str(obj) == str(item):
            return obj
    raise KeyError(item)


def parse_value(p, raw):
    """One query value as parameter ``p`` declares it.

    Parameters
    ----------
    p : param.Parameter
        The declaration (type, bounds, step, objects).
    raw : str
        The query value as it stands in the URL.

    Returns
    -------
    value, reason
        The value to use and, when it differs from what the URL says (rounded
        into the bounds, unknown items dropped), why; ``reason`` is None for a
        value used as given.

    Raises
    ------
    Invalid
        A value that cannot be read as the parameter's type.
    """
    if isinstance(p, param.Boolean):
        if raw not in ("true", "false"):
            raise Invalid("not true or false")
        return raw == "true", None
    if isinstance(p, param.Number):
        return _clip(p, _number(raw, isinstance(p, param.Integer)), getattr(p, "step", None))
    if isinstance(p, param.Range):
        value = _list(raw)
        if len(value) != 2:
            raise Invalid("not a pair of numbers")
        lo, hi = (_number(v, False) for v in value)
        if lo > hi:
            raise Invalid("its lower end is above its upper end")
        (lo, why_lo), (hi, why_hi) = (_clip(p, v, getattr(p, "step", None)) for v in (lo, hi))
        return (lo, hi), why_lo or why_hi
    if isinstance(p, param.ListSelector):
        items, unknown = [], []
        for item in _list(raw):
            try:
                items.append(_member(p, item))
            except KeyError:
                unknown.append(str(item))
        return items, (f"{', '.join(unknown)} not among the choices" if unknown else None)
    if isinstance(p, param.Selector):
        if raw == "null" and p.allow_None:
            return None, None
        try:
            return _member(p, raw), None
        except KeyError:
            raise Invalid(f"not one of {', '.join(str(o) for o in p.objects)}") from None
    if isinstance(p, param.String):
        return raw, None
    raise Invalid("cannot be set from the URL")


def serialize(p, value):
    """A parameter value as query text (the inverse of :func:`parse_value`)."""
    if value is None:
        return "null"
    if isinstance(p, param.Boolean):
        return "true" if value else "false"
    if isinstance(p, param.Integer):
        return str(int(value))
    if isinstance(p, param.Number):
        return repr(round_to_step(value, getattr(p, "step", None)))
    if isinstance(p, param.Range):
        return json.dumps([round_to_step(v, getattr(p, "step", None)) for v in value])
    if isinstance(p, param.ListSelector):
        return json.dumps(list(value))
    return str(value)


def parse(parameterized, query, names):
    """The values of ``query`` (a dict of raw strings) for the parameters ``names``.

    Returns
    -------
    values : dict
        Parameter name -> value to set (only the names the query holds).
    notes : list of Note
        Values that could not be used as given.
    pending : list of str
        Names whose allowed objects are not known yet (an empty Selector):
        parse them again once they are.
    """
    values, notes, pending = {}, [], []
    for name in names:
        if name not in query:
            continue
        p = parameterized.param[name]
        if isinstance(p, param.Selector) and not isinstance(p, param.ListSelector) and not p.objects:
            pending.append(name)
            continue
        raw = query[name]
        current = serialize(p, getattr(parameterized, name))
        try:
            value, reason = parse_value(p, raw)
        except Invalid as exc:
            notes.append(Note(name, raw, current, str(exc)))
            continue
        if reason:
            notes.append(Note(name, raw, serialize(p, value), reason))
        values[name] = value
    return values, notes, pending


class QuerySync:
    """Keep a Location's query string in step with some parameters.

    Parameters
    ----------
    parameterized : param.Parameterized
    location : panel.io.location.Location
        ``pn.state.location``.
    names : sequence of str
        The parameters kept in the URL (query key = parameter name).
    """

    def __init__(self, parameterized, location, names):
        self.parameterized, self.location, self.names = parameterized, location, list(names)
        self.query = dict(parse_qsl((location.search or "").lstrip("?"), keep_blank_values=True))

    def read(self, names=None):
        """:func:`parse` the page's query for ``names`` (default all)."""
        return parse(self.parameterized, self.query, self.names if names is None else names)

    def start(self):
        """Write every parameter to the URL (the values in use, bad ones
        replaced) and follow their changes from now on."""
        self._write(self.names)
        self.parameterized.param.watch(lambda *events: self._write([e.name for e in events]), self.names)
        # The browser sends its own address when it connects, over the one written here: write
        # it again once the page has loaded.
        doc = pn.state.curdoc
        if doc is not None and doc.session_context is not None:
            pn.state.onload(lambda: self._write(self.names))

    def _write(self, names):
        for name in names:
            value = getattr(self.parameterized, name)
            if value is None:
                self.query.pop(name, None)
            else:
                self.query[name] = serialize(self.parameterized.param[name], value)
        self.location.search = "?" + urlencode(self.query)
