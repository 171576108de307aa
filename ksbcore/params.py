"""Every parameter of the chain, declared once with its metadata.

:class:`Params` is a frozen, hashable dataclass (a Params is a cache key).
Each field is declared by :func:`_field` with a :class:`Spec`: its group
(stars, PSF fit, galaxy weights, samples, method, instrument), label, unit,
help text, hard bounds (checked on construction) and soft bounds (the range
of a control), choices, and the cached product it changes first
(:data:`PRODUCTS`).  From that one declaration come

- validation (:meth:`Params.__post_init__`, one line per problem),
- the cache keys (:meth:`Params.key`: the fields a product depends on),
- whether a change is expensive (:attr:`Spec.expensive`: it re-measures or re-fits),
- the CLI's options (``ksbcore run --param name=value``, ``--params file.toml``,
  ``--name value``; :func:`parse_value`, :func:`from_mapping`) and the
  dashboard's controls (:func:`specs`).

Adding a parameter is one edit: a field below (then use it where it acts).

Units: pixels unless a name says otherwise; see :mod:`ksbcore.conventions`.
"""

import dataclasses
import math
import numbers
import tomllib

from . import instrument, strategies
from .errors import DataError
from .noise_bias import CORRECTIONS as NOISE_BIAS_CORRECTIONS
from .wfpc2 import DEFAULT_SOLUTION, WF_CHIPS

__all__ = ["Params", "Spec", "GROUPS", "PRODUCTS", "DISTORTION_NONE", "specs", "spec", "parse_value",
           "from_mapping", "read_params_file"]

#: ``Params.distortion`` value that switches the camera-distortion correction off.
DISTORTION_NONE = instrument.DISTORTION_NONE

#: Groups of parameters, in the order a user meets them: name -> title.
GROUPS = {"stars": "Stars", "psf": "PSF fit", "galaxies": "Galaxy weights", "samples": "Samples",
          "method": "Method", "instrument": "Instrument"}

#: Cached products of :class:`ksbcore.pipeline.Pipeline` -> the products they
#: are made from.  A parameter names the first product it changes; a
#: product's key holds every parameter of it and of what it is made from.
PRODUCTS = {
    "star_moments": (),
    "star_selection": ("star_moments",),
    "psf_stars": ("star_selection",),
    "psf_model": ("psf_stars",),
    "galaxy_moments": (),
    "corrected": ("galaxy_moments", "psf_model"),
    "samples": ("corrected",),
}


def _upstream(product):
    out = {product}
    for parent in PRODUCTS[product]:
        out |= _upstream(parent)
    return out


@dataclasses.dataclass(frozen=True)
class Spec:
    """Metadata of one parameter.

    Attributes
    ----------
    group : str
        A key of :data:`GROUPS`.
    label, unit, help : str
        For controls, ``--help`` and error messages (unit "" if none).
    kind : {"float", "int", "str", "floats", "ints", "strs"}
        Value type; the plural kinds are tuples.
    affects : str
        The first cached product (:data:`PRODUCTS`) the parameter changes.
    bounds : (lo, hi) or None
        Hard bounds (None ends are open), checked on construction;
        ``inclusive`` says whether each end is allowed.
    soft_bounds : (lo, hi) or None
        The range a control offers (values outside are still valid).
    step : float or None
        Control step.
    choices : tuple or callable or None
        Allowed values (a callable is asked each time: registries grow).
    allow_none : bool
        None is a valid value (e.g. no sigma clipping).
    length : int or None
        Required length of a tuple value.
    active_if : (str, value) or None
        The parameter matters only when the other parameter has that value
        (it is left out of the cache keys otherwise).
    record_default : bool
        False for a parameter added after outputs existed: at its default
        value it is left out of the outputs' metadata
        (:func:`ksbcore.outputs.run_meta`), so that a run which does not use
        it writes the same files as before it existed.
    """

    group: str
    label: str
    unit: str = ""
    help: str = ""
    kind: str = "float"
    affects: str = "samples"
    bounds: tuple | None = None
    inclusive: tuple = (True, True)
    soft_bounds: tuple | None = None
    step: float | None = None
    choices: object = None
    allow_none: bool = False
    length: int | None = None
    active_if: tuple | None = None
    record_default: bool = True

    @property
    def expensive(self):
        """True if a change re-measures or re-fits (seconds, not milliseconds)."""
        return self.affects not in ("samples", "corrected")

    def allowed(self):
        """The allowed values (None: any of the kind within the bounds)."""
        return tuple(self.choices()) if callable(self.choices) else self.choices


def _field(default, group, label, **kwargs):
    return dataclasses.field(default=default, metadata={"spec": Spec(group, label, **kwargs)})


def _distortion_choices():
    return instrument.all_distortion_solutions()


@dataclasses.dataclass(frozen=True)
class Params:
    """Every parameter of the chain; hashable, so a Params is a cache key.

    Construct with keywords (``Params(fit_order=3)``), change with
    ``dataclasses.replace``.  Each field's label, unit, bounds and help are in
    its :class:`Spec` (:func:`specs`); ``ksbcore run --help`` lists them.
    Lists become tuples.  Bad values raise :class:`ksbcore.errors.DataError`
    naming every problem.
    """

    # --- stars: which stars, measured how, selected how ------------------------------
    star_fields: tuple = _field(
        ("M4", "NGC6572"), "stars", "Star fields", kind="strs", affects="psf_model",
        help="Star fields combined into the PSF model (the paper: M4 + NGC 6572); if the default names are "
             "not in the data set, all its star fields are used.")
    omega_star: float = _field(
        2.0, "stars", "ω* star weight width", unit="px", affects="star_moments", bounds=(0, None),
        inclusive=(False, True), soft_bounds=(1.0, 4.0), step=0.25,
        help="Width of the Gaussian weight for star moments, pixels (paper: 2).")
    star_snr_min: float = _field(
        30.0, "stars", "Star S/N minimum", affects="star_selection", soft_bounds=(5.0, 200.0), step=5.0,
        help="Stars with weighted-flux S/N below this are rejected as faint.")
    star_min_separation: float = _field(
        5.0, "stars", "Star neighbour distance minimum", unit="px", affects="star_selection", bounds=(0, None),
        soft_bounds=(0.0, 20.0), step=0.5,
        help="Stars with a catalogue neighbour closer than this are rejected, pixels.")
    star_max_contamination: float = _field(
        0.003, "stars", "Star neighbour contamination maximum", affects="star_selection", bounds=(0, None),
        inclusive=(False, True), soft_bounds=(0.0005, 0.05), step=0.0005,
        help="Stars whose catalogue neighbours, farther than the minimum distance, still change their "
             "ellipticity by more than this (ksbcore.selection.neighbour_contamination) are rejected; "
             "inf keeps every star.")
    saturation_fraction: float = _field(
        0.9, "stars", "Saturation fraction", affects="star_selection", bounds=(0, None), inclusive=(False, True),
        soft_bounds=(0.5, 1.0), step=0.05,
        help="Stars whose peak pixel exceeds this fraction of the image's saturation level (header "
             "SATURATE/SATLEVEL or the field's saturation_dn) are rejected.")
    # --- PSF fit ----------------------------------------------------------------------
    fit_order: int = _field(
        5, "psf", "PSF fit order", kind="int", affects="psf_model", bounds=(0, None), soft_bounds=(0, 7),
        help="Order of the polynomial in chip position fitted to each PSF moment, per chip (paper: 5).")
    clip_sigma: float | None = _field(
        3.0, "psf", "PSF fit clipping", unit="sigma", affects="psf_model", bounds=(0, None),
        inclusive=(False, True), allow_none=True, soft_bounds=(2.0, 6.0), step=0.5,
        help="Sigma clipping of the PSF fit, robust standard deviations (none: no clipping).")
    # --- galaxy weights ---------------------------------------------------------------
    weight_rule: str = _field(
        "rrg", "galaxies", "Galaxy weight rule", kind="str", affects="galaxy_moments", choices=("rrg", "fixed"),
        help="'rrg': omega = max(omega_min, sqrt(A / pi)) from the detection area A (the paper's rule, section "
             "w_choice); 'fixed': omega = omega_fixed for every galaxy.")
    omega_min: float = _field(
        2.0, "galaxies", "ω min", unit="px", affects="galaxy_moments", bounds=(0, None), inclusive=(False, True),
        soft_bounds=(1.0, 4.0), step=0.25, active_if=("weight_rule", "rrg"),
        help="Lower bound of the 'rrg' galaxy weight width, pixels (paper: 2, as ω*).")
    omega_fixed: float = _field(
        2.0, "galaxies", "ω fixed", unit="px", affects="galaxy_moments", bounds=(0, None),
        inclusive=(False, True), soft_bounds=(1.0, 6.0), step=0.25, active_if=("weight_rule", "fixed"),
        help="Galaxy weight width of the 'fixed' rule, pixels.")
    # --- method -----------------------------------------------------------------------
    method: str = _field(
        "improved", "method", "Method", kind="str", affects="psf_stars", choices=strategies.names,
        help="Correction method (ksbcore.strategies): 'paper' the paper's series for the weight and "
             "isotropic corrections; 'improved' exact Gaussian inversions (ksbcore.psf, ksbcore.correct).")
    noise_bias: str = _field(
        "none", "method", "Noise-bias correction", kind="str", affects="galaxy_moments",
        choices=NOISE_BIAS_CORRECTIONS, active_if=("method", "exact"), record_default=False,
        help="'second_order': subtract each galaxy's second-order pixel-noise bias of e and of its term of "
             "the shear susceptibility G, the centroid's noise included (ksbcore.noise_bias), from the "
             "shear; method 'exact' only (the other methods measure no such bias). 'renoise': the same "
             "biases measured on the pixels themselves, extrapolating copies with more noise to zero noise "
             "(ksbcore.renoise; five measurements of each galaxy, seeded per chip). 'renoise_selection': "
             "renoise, and the response of the galaxy selection to shear added to G (ksbcore.selection_response; "
             "what renoise leaves on small galaxies at low S/N). 'none': the plain <e>/G.")
    # --- instrument -------------------------------------------------------------------
    # defaults are WFPC2's (the paper's camera); for another instrument the pipeline
    # uses its science chips and default solution instead (Pipeline.resolve)
    distortion: str = _field(
        DEFAULT_SOLUTION, "instrument", "Camera distortion solution", kind="str", affects="psf_stars",
        choices=_distortion_choices,
        help="Published camera distortion polynomial of the data set's instrument used for the d correction "
             "('none' for data without camera distortion; the default is the instrument's).")
    chips: tuple = _field(
        WF_CHIPS, "instrument", "Chips", kind="ints", affects="psf_model",
        help="Chips used for the PSF model, the statistics and the shear (default the instrument's science "
             "chips: WFPC2's WF chips 2, 3, 4).")
    # --- samples (cheap: nothing is re-measured or re-fitted) -------------------------
    small_range: tuple = _field(
        (1.0, 1.5), "samples", "Small galaxies d'", unit="px", kind="floats", length=2, soft_bounds=(0.5, 4.0),
        help="Observed radius d' bounds lo < d' < hi of the small-galaxy subsample, pixels (paper 1.0, 1.5).")
    large_min: float = _field(
        1.5, "samples", "Large galaxies d' >", unit="px", bounds=(0, None), soft_bounds=(0.5, 4.0), step=0.05,
        help="Large galaxies d' > large_min, pixels (tab:stats 1.5; the paper's profile figures 1.2).")
    e_max: float = _field(
        1.0, "samples", "e < cut", bounds=(0, None), inclusive=(False, True), soft_bounds=(0.1, 2.0), step=0.05,
        help="Keep galaxies with |e| < e_max at each stage (paper: 1).")
    radial_bins: int = _field(
        8, "samples", "Radial bins", kind="int", bounds=(1, None), soft_bounds=(2, 20),
        help="Bins of the rotated-ellipticity profiles from the chip centre out to the chip corner.")
    shear_sample: str = _field(
        "large", "samples", "Shear sample", kind="str", choices=("large", "small", "all"),
        help="Galaxies used for shear.ecsv (final stage d,a,i, |e| < e_max).")

    def __post_init__(self):
        problems = []
        for f in dataclasses.fields(self):
            value, problem = _coerce(f.name, f.metadata["spec"], getattr(self, f.name))
            object.__setattr__(self, f.name, value)
            if problem:
                problems.append(f"{f.name}={getattr(self, f.name)!r} ({problem})")
        if not problems and not self.small_range[0] < self.small_range[1]:
            problems.append(f"small_range={self.small_range!r} (must be (lo, hi) with lo < hi)")
        if problems:
            raise DataError("Params: " + "; ".join(problems))

    def is_active(self, name):
        """False if parameter ``name`` does not matter with the other values (:attr:`Spec.active_if`)."""
        condition = spec(name).active_if
        return condition is None or getattr(self, condition[0]) == condition[1]

    def key(self, product, **resolved):
        """Cache key of ``product`` (:data:`PRODUCTS`): ``(name, value)`` of
        every active parameter it depends on, with ``resolved`` values in place
        of the given ones (e.g. the star fields actually found)."""
        wanted = _upstream(product)
        return tuple((f.name, resolved.get(f.name, getattr(self, f.name))) for f in dataclasses.fields(self)
                     if f.metadata["spec"].affects in wanted and self.is_active(f.name))

    def values(self, *names):
        """``(name, value)`` of the named parameters (a cache key for a product of those only)."""
        return tuple((n, getattr(self, n)) for n in names)

    def group(self, name):
        """The parameters of one group (:data:`GROUPS`) as a dict."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.metadata["spec"].group == name}

    def to_dict(self):
        """Plain values (lists for tuples): for provenance and TOML/JSON files."""
        return {f.name: (list(v) if isinstance(v, tuple) else v)
                for f, v in ((f, getattr(self, f.name)) for f in dataclasses.fields(self))}


def specs():
    """Parameter name -> :class:`Spec`, in declaration order (grouped)."""
    return {f.name: f.metadata["spec"] for f in dataclasses.fields(Params)}


def spec(name):
    """The :class:`Spec` of parameter ``name`` (a :class:`DataError` naming the parameters if unknown)."""
    known = specs()
    if name not in known:
        msg = f"unknown parameter {name!r} (parameters: {', '.join(known)})"
        raise DataError(msg)
    return known[name]


_SCALAR = {"float": float, "int": int, "str": str, "floats": float, "ints": int, "strs": str}


def _coerce(name, s, value):
    """``(value, problem)``: the value in its canonical type (tuples for the
    plural kinds, so a Params stays hashable) and what is wrong with it ("" if nothing)."""
    if value is None:
        return value, "" if s.allow_none else "must be given"
    convert = _SCALAR[s.kind]
    if s.kind.endswith("s"):
        value = (value,) if isinstance(value, (str, int, float)) else tuple(value)
        try:
            value = tuple(convert(v) for v in value)
        except (TypeError, ValueError):
            return value, f"must be a sequence of {s.kind[:-1]}"
        if s.length is not None and len(value) != s.length:
            return value, f"must have {s.length} values"
        items = value
    else:
        if s.kind in ("int", "float") and (isinstance(value, bool) or not isinstance(value, numbers.Real)):
            return value, f"must be a number{_bounds_text(s)}"
        if s.kind == "int" and not float(value).is_integer():
            return value, f"must be an integer{_bounds_text(s)}"
        if s.kind == "str" and not isinstance(value, str):
            return value, "must be a string"
        value = convert(value)
        items = (value,)
    allowed = s.allowed()
    if allowed is not None and any(v not in allowed for v in items):
        return value, f"expected one of {', '.join(map(str, allowed))}"
    if s.bounds is not None and not all(_within(v, s) for v in items):
        return value, f"must be {'an integer' if s.kind in ('int', 'ints') else 'a number'}{_bounds_text(s)}"
    return value, ""


def _within(v, s):
    lo, hi = s.bounds
    if isinstance(v, float) and math.isnan(v):
        return False
    ok_lo = lo is None or (v >= lo if s.inclusive[0] else v > lo)
    ok_hi = hi is None or (v <= hi if s.inclusive[1] else v < hi)
    return ok_lo and ok_hi


def _bounds_text(s):
    if s.bounds is None:
        return ""
    lo, hi = s.bounds
    parts = []
    if lo is not None:
        parts.append(f"{'>=' if s.inclusive[0] else '>'} {lo}")
    if hi is not None:
        parts.append(f"{'<=' if s.inclusive[1] else '<'} {hi}")
    unit = f" {s.unit}" if s.unit else ""
    return " " + " and ".join(parts) + unit if parts else ""


def parse_value(name, text):
    """A parameter's value from command-line text: numbers, ``none``, and
    comma-separated tuples (``--param chips=2,3`` , ``small_range=1.0,1.4``)."""
    s = spec(name)
    if s.allow_none and text.strip().lower() in ("none", ""):
        return None
    convert = _SCALAR[s.kind]
    try:
        if s.kind.endswith("s"):
            return tuple(convert(part.strip()) for part in text.split(",") if part.strip())
        if s.kind == "int":
            number = float(text)
            return int(number) if number.is_integer() else number
        return convert(text)
    except ValueError:
        msg = f"parameter {name}: cannot read {text!r} as {'a ' + s.kind if s.kind != 'int' else 'an integer'}"
        raise DataError(msg) from None


def from_mapping(values, base=None):
    """A :class:`Params` from ``base`` (default the defaults) with ``values``
    changed; ``values`` may be flat (``{"fit_order": 3}``) or grouped as in
    :data:`GROUPS` (``{"psf": {"fit_order": 3}}``).  Unknown names are an error."""
    flat = {}
    for name, value in values.items():
        if name in GROUPS and isinstance(value, dict):
            for inner, v in value.items():
                if spec(inner).group != name:
                    msg = f"parameter {inner!r} is not in group [{name}] (it is in [{spec(inner).group}])"
                    raise DataError(msg)
                flat[inner] = v
        else:
            spec(name)
            flat[name] = value
    return dataclasses.replace(base or Params(), **flat)


def read_params_file(path):
    """The parameters of a TOML file (flat keys or ``[group]`` tables), as a dict."""
    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except tomllib.TOMLDecodeError as exc:
        msg = f"{path}: not a valid TOML parameter file: {exc}"
        raise DataError(msg) from None
