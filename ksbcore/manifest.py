"""The schema of a data set's manifest, ``dataset.toml``: every key, once.

:data:`TOP_KEYS` and :data:`FIELD_KEYS` list every key ksbcore knows, with
its type, allowed values, default, whether it changes results, and what reads
it; the README's "Data sets" section and :func:`schema_markdown` are made
from this list.  :func:`parse_manifest` checks a parsed TOML document against
it without coercion: a string where a boolean is expected
(``one_based = "false"``), a number where a string is expected
(``pointing = 2``, ``image = 42``), a duplicate field name or pointing label,
a relative path leaving the data set's directory, all raise
:class:`ksbcore.errors.DataError` with one line that names the manifest, the
field and the key.  Unknown keys are kept as metadata and reported (a typo
of a key that changes results would otherwise pass silently), as are
missing keys that change results (:func:`dataset_warnings`, which the CLI
prints and the dashboard can show).

Paths (``image``, ``catalogue``, ``truth``) are relative to the data set's
directory, which they may not leave (no ``..`` out of it), unless absolute.
"""

import csv
import dataclasses
import difflib
import math
import os
import re
from pathlib import Path, PurePath

from astropy.io import fits
from astropy.table import Table

from . import instrument
from .errors import DataError

__all__ = ["Key", "TOP_KEYS", "FIELD_KEYS", "FIELD_KINDS", "INSTRUMENTS", "parse_manifest",
           "dataset_warnings", "schema_markdown", "SATURATION_KEYWORDS"]

FIELD_KINDS = ("stars", "model_psf", "galaxies")
#: Instruments a data set may name (``instrument`` key): those registered
#: with :func:`ksbcore.instrument.register` (asked when a manifest is read).
INSTRUMENTS = instrument.names
#: Header keywords that give an image's saturation level (image units).  Not
#: WFPC2's ATODSAT: in its SCI headers that is the *number* of A/D-saturated
#: pixels (0 in U2EQ0201T), which read as a level would reject every star.
SATURATION_KEYWORDS = ("SATURATE", "SATLEVEL")


@dataclasses.dataclass(frozen=True)
class Key:
    """One manifest key.

    ``type`` is one of ``"str"``, ``"bool"``, ``"number"`` (int or float,
    finite), ``"int"``, ``"path"`` (a string, resolved against the data set's
    directory), ``"choice"`` (a string among ``choices``, a tuple or a callable
    returning one).  ``kinds`` limits
    a field key to fields of those kinds (empty: every kind).  ``results``
    says whether the value changes ksbcore's numbers; ``reads`` what reads it.
    """

    name: str
    type: str
    doc: str
    required: bool = False
    default: object = None
    choices: object = ()

    def allowed(self):
        """The allowed values of a ``"choice"`` key."""
        return tuple(self.choices()) if callable(self.choices) else tuple(self.choices)
    kinds: tuple = ()
    results: bool = False
    reads: str = "recorded as metadata only"
    positive: bool = False


TOP_KEYS = (
    Key("name", "str", "Name shown in the dashboard and written into every output table.",
        default="the directory's name", reads="outputs' metadata, dashboard"),
    Key("simulated", "bool", "true for simulated data: the dashboard and the CLI say so wherever the data "
        "are shown.", default=False, reads="outputs' metadata, dashboard, CLI"),
    Key("description", "str", "One paragraph about the data set.", default="", reads="dashboard"),
    Key("truth", "path", "Table of the input shear (columns pointing, chip, gamma1_true, gamma2_true): the "
        "recovered shear is compared with it.", reads="shear.ecsv (gamma*_true, truth_fit), dashboard"),
    Key("instrument", "choice", "The camera, which gives the chips and the camera distortion.",
        default="WFPC2", choices=INSTRUMENTS, results=True, reads="chips, camera distortion (only WFPC2 today)"),
    Key("seed", "int", "Seed of a simulated data set.", reads="recorded as metadata only"),
)

FIELD_KEYS = (
    Key("name", "str", "Unique name of the field (stars: the names M4 and NGC6572 are the paper's default "
        "star fields; otherwise every star field is used).", required=True, reads="everything"),
    Key("kind", "choice", "stars (builds the PSF model), model_psf (noiseless model-PSF grids, e.g. Tiny Tim) "
        "or galaxies.", required=True, choices=FIELD_KINDS, results=True, reads="everything"),
    Key("image", "path", "FITS exposure: one SCI extension per chip with DETECTOR (as archival WFPC2), or one "
        "image.", required=True, results=True, reads="measurement"),
    Key("catalogue", "path", "FITS or ECSV table: x, y (pixels), chip; area (detection area, px^2) for galaxies; "
        "mag optional.", required=True, results=True, reads="measurement"),
    Key("one_based", "bool", "true if the catalogue's x, y are 1-based (SExtractor, IRAF, FOCAS): 1 is "
        "subtracted.", default=False, results=True, reads="catalogue reader"),
    Key("pointing", "str", "Label of the pointing, matched against the truth table's pointing column (a "
        "string: write \"01\", not 1); unique among galaxy fields.", default="the field's name",
        kinds=("galaxies",), results=True, reads="shear.ecsv, truth match"),
    Key("saturation_dn", "number", "Saturation level in image units: stars with a pixel above 0.9 x this are "
        "not used for the PSF model. Needed unless the image header has SATURATE or SATLEVEL.",
        results=True, reads="star selection", positive=True),
    Key("focus_um", "number", "Secondary-mirror focus offset, microns (labels the model-PSF fields).",
        reads="model PSF labels (dashboard, stats.ecsv sample names)"),
    Key("noiseless", "bool", "true for noiseless model images.", default=False),
    Key("description", "str", "One line about the field.", default=""),
    Key("units", "str", "Pixel units, e.g. \"DN, sky subtracted\" (the sky is estimated and subtracted "
        "from each chip regardless).", default=""),
    Key("exptime_s", "number", "Exposure time, s.", positive=True),
    Key("gain_e_per_dn", "number", "Detector gain, e-/DN (the pixel noise is measured from the image).",
        positive=True),
    Key("read_noise_e", "number", "Read noise, e-."),
    Key("sky_dn", "number", "Sky level, DN (the sky is measured from the image)."),
    Key("sky_sigma_dn", "number", "Sky noise, DN per pixel (the noise is measured from the image)."),
    Key("zeropoint_mag", "number", "Magnitude zero point."),
    Key("mag_limit", "number", "Catalogue magnitude limit."),
    Key("detection", "str", "How the catalogue was detected."),
    Key("psf_state", "str", "Simulator: the PSF state used."),
    Key("radial_astig_waves", "number", "Simulator: radial astigmatism, waves."),
    Key("astig_z5_waves", "number", "Simulator: Zernike 5 astigmatism, waves."),
    Key("astig_z6_waves", "number", "Simulator: Zernike 6 astigmatism, waves."),
    Key("detections", "path", "`ksbcore prepare`: every detection of the field with its class (star, galaxy, "
        "artefact) and the flags saying why it was kept, masked or rejected."),
    Key("filter", "str", "`ksbcore prepare`: the filter (header FILTNAM1)."),
    Key("exposures", "str", "`ksbcore prepare`: the exposures combined (ROOTNAMEs)."),
    Key("n_exposures", "int", "`ksbcore prepare`: how many exposures were combined."),
    Key("cr_rejected", "bool", "`ksbcore prepare`: whether cosmic rays were rejected (false for one exposure)."),
    Key("dq_file", "bool", "`ksbcore prepare`: whether data-quality files masked bad pixels."),
)

_TOP = {k.name: k for k in TOP_KEYS}
_FIELD = {k.name: k for k in FIELD_KEYS}
_TOML_TYPES = {bool: "boolean", int: "integer", float: "float", str: "string", list: "array", dict: "table"}


def _describe(value):
    kind = next((name for t, name in _TOML_TYPES.items() if type(value) is t), type(value).__name__)
    text = repr(value)
    return f"{text[:40]}{'...' if len(text) > 40 else ''} ({kind})"


def _check_value(key, value, where, directory):
    """The value of ``key`` checked (paths resolved); DataError otherwise."""
    def fail(expected):
        raise DataError(f"{where}: key {key.name} must be {expected}, got {_describe(value)}")

    if key.type == "bool":
        if not isinstance(value, bool):
            fail("true or false (a TOML boolean, unquoted)")
        return value
    if key.type in ("number", "int"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            fail("a number (unquoted)" if key.type == "number" else "an integer")
        if key.type == "int" and not isinstance(value, int):
            fail("an integer")
        if not math.isfinite(value):
            fail("a finite number")
        if key.positive and not value > 0:
            fail("a positive number")
        return value
    if not isinstance(value, str):
        hint = ' (quote it: "01")' if key.name == "pointing" else ""
        fail(("a string" if key.type != "path" else "a string (a path)") + hint)
    if key.type == "choice" and value not in key.allowed():
        raise DataError(f"{where}: key {key.name} {value!r} is not allowed (expected one of "
                        f"{', '.join(key.allowed())})")
    if key.type == "str" and key.name == "name" and not value.strip():
        fail("a non-empty string")
    if key.type == "path":
        return _resolve(value, where, key.name, directory)
    return value


def _resolve(value, where, name, directory):
    if not value or "\0" in value:
        raise DataError(f"{where}: key {name} must be a file path, got {value!r}")
    path = PurePath(value)
    if path.is_absolute():
        return Path(path)
    if ".." in Path(os.path.normpath(path)).parts:
        raise DataError(f"{where}: key {name} = {value!r} leaves the data set's directory "
                        "(relative paths stay inside it; give an absolute path for files elsewhere)")
    return Path(directory) / path


def _unknown(name, known, where):
    close = difflib.get_close_matches(name, known, n=1)
    hint = f" (did you mean {close[0]}?)" if close else ""
    return f"{where}: unknown key {name}{hint}; kept as metadata, not read by ksbcore"


def parse_manifest(spec, manifest, directory):
    """Check a parsed ``dataset.toml`` against the schema.

    Parameters
    ----------
    spec : dict
        The TOML document (``tomllib.loads``).
    manifest : str or Path
        The manifest's path, for messages.
    directory : Path
        The data set's directory (relative paths resolve against it).

    Returns
    -------
    top : dict
        Top-level values with defaults filled (``truth`` a Path or None).
    fields : list of dict
        One per ``[[fields]]`` entry: every key given (paths resolved); keys
        not given take the defaults of :data:`FIELD_KEYS` where they are read.
    warnings : list of str
        One line per unknown key.

    Raises
    ------
    DataError
        One line naming the manifest, the field and the key.
    """
    warnings = []
    top = {}
    for name, value in spec.items():
        if name == "fields":
            continue
        if name not in _TOP:
            if name in _FIELD and name not in _TOP:
                raise DataError(f"{manifest}: key {name} belongs inside a [[fields]] entry, not at the top")
            warnings.append(_unknown(name, list(_TOP), str(manifest)))
            continue
        top[name] = _check_value(_TOP[name], value, str(manifest), directory)
    top.setdefault("name", Path(directory).name)
    top.setdefault("simulated", False)
    top.setdefault("description", "")
    top.setdefault("instrument", "WFPC2")
    top.setdefault("truth", None)

    entries = spec.get("fields")
    if entries is None:
        raise DataError(f"{manifest}: no [[fields]] listed")
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise DataError(f"{manifest}: fields must be [[fields]] tables, got {_describe(entries)}")
    if not entries:
        raise DataError(f"{manifest}: no [[fields]] listed")
    fields, names, pointings = [], {}, {}
    for index, entry in enumerate(entries):
        label = entry.get("name")
        where = f"{manifest}: field {index + 1}" + (f" ({label})" if isinstance(label, str) else "")
        missing = [k.name for k in FIELD_KEYS if k.required and k.name not in entry]
        if missing:
            raise DataError(f"{where} lacks {', '.join(missing)} (required key(s))")
        kind = _check_value(_FIELD["kind"], entry["kind"], where, directory)
        out = {}
        for name, value in entry.items():
            key = _FIELD.get(name)
            if key is None:
                warnings.append(_unknown(name, list(_FIELD), where))
                out[name] = value
                continue
            if key.kinds and kind not in key.kinds:
                raise DataError(f"{where}: key {name} applies to {' and '.join(key.kinds)} fields, "
                                f"not to a {kind} field")
            out[name] = _check_value(key, value, where, directory)
        if out["name"] in names:
            raise DataError(f"{where}: key name {out['name']!r} repeats field {names[out['name']]}; "
                            "field names must be unique")
        names[out["name"]] = index + 1
        if kind == "galaxies":
            pointing = out.get("pointing", out["name"])
            if pointing in pointings:
                raise DataError(f"{where}: key pointing {pointing!r} repeats field "
                                f"{pointings[pointing]}; pointing labels must be unique")
            pointings[pointing] = index + 1
        fields.append(out)
    return top, fields, warnings


def dataset_warnings(dataset):
    """One line per problem that changes results without stopping a run.

    The unknown keys found when the manifest was read, and the missing keys
    that change results: a star field with neither ``saturation_dn`` nor a
    saturation keyword (:data:`SATURATION_KEYWORDS`) in its image's headers
    keeps its saturated stars in the PSF model (on the sample data, 627
    instead of 477 M4 stars).  Reads image headers only.  For the CLI (which
    prints them) and the dashboard.  Also a galaxy field whose pointing the
    truth table lacks, or whose catalogue has no ``area`` column for the
    weight rule (reads the truth table and the galaxy catalogues).
    """
    lines = list(getattr(dataset, "warnings", ()))
    for spec in dataset.fields:
        if spec.kind != "stars" or "saturation_dn" in spec.meta:
            continue
        try:
            with fits.open(spec.image, memmap=False) as hdul:
                in_header = any(key in hdu.header for hdu in hdul for key in SATURATION_KEYWORDS)
        except (OSError, ValueError):
            in_header = False  # an unreadable image is reported when it is read
        if not in_header:
            lines.append(f"{dataset.path / 'dataset.toml'}: field {spec.name} has no saturation_dn and its image "
                         f"no {'/'.join(SATURATION_KEYWORDS)} keyword: saturated stars are not rejected "
                         "from the PSF model")
    lines += _truth_warnings(dataset)
    lines += _area_warnings(dataset)
    return lines


def _area_warnings(dataset):
    """Galaxy catalogues without the detection area the paper's weight rule
    needs: every galaxy would get the weight omega_min."""
    lines = []
    for spec in dataset.fields:
        if spec.kind != "galaxies":
            continue
        try:
            columns = catalogue_columns(spec.catalogue)
        except Exception:  # noqa: BLE001 - an unreadable catalogue is reported when it is read
            continue
        if "area" not in columns:
            lines.append(f"{dataset.path / 'dataset.toml'}: field {spec.name}: catalogue {spec.catalogue.name} has "
                         "no area column: with the rrg weight rule every galaxy gets omega_min")
    return lines


def catalogue_columns(path):
    """A catalogue's column names, from its header alone (what
    ``Table.read(path).colnames`` gives, without reading its rows: a
    200-pointing survey's catalogues read whole cost the dashboard's first
    page seconds).

    An ECSV file's names are its first line that is not a comment, split at
    its header's ``delimiter`` (a space unless it says otherwise; names may
    be quoted), as astropy reads them; parsing its YAML header would cost
    3.5 ms a catalogue.  A FITS file's first table HDU gives its columns
    from its header (the data are not read).
    """
    if str(path).lower().endswith(".ecsv"):
        delimiter = " "
        with open(path, encoding="utf-8") as f:
            for line in f:
                text = line.strip()
                if text.startswith("#"):
                    found = _ECSV_DELIMITER.match(text)
                    delimiter = found.group(1) if found else delimiter
                elif text:
                    return next(csv.reader([text], delimiter=delimiter, quotechar='"',
                                           skipinitialspace=delimiter == " "))
        return Table.read(path, format="ascii.ecsv").colnames  # no line of names: astropy's own answer
    with fits.open(path, lazy_load_hdus=True) as hdul:
        for hdu in hdul:
            if isinstance(hdu, (fits.BinTableHDU, fits.TableHDU)):
                return list(hdu.columns.names)
    return Table.read(path, format="fits").colnames  # no table HDU: astropy's own error


#: An ECSV header's delimiter line (``# delimiter: ','``).
_ECSV_DELIMITER = re.compile(r"#\s*delimiter:\s*['\"]?([^'\"\s])['\"]?\s*$")


def _truth_warnings(dataset):
    """Galaxy fields whose pointing label the truth table lacks (their input
    shear would silently be NaN, e.g. pointing "1" against a truth's "01")."""
    if dataset.truth is None:
        return []
    try:
        truth = dataset.read_truth()
    except DataError:
        return []  # reported as an error when the shear is compared
    known = sorted({str(p) for p in truth["pointing"]})
    lines = []
    for spec in dataset.fields:
        if spec.kind == "galaxies":
            label = spec.meta.get("pointing", spec.name)
            if label not in known:
                shown = ", ".join(repr(k) for k in known[:6]) + (", ..." if len(known) > 6 else "")
                lines.append(f"{dataset.path / 'dataset.toml'}: field {spec.name}: key pointing {label!r} is not in "
                             f"the truth table {dataset.truth.name} (has {shown}): no input shear for it")
    return lines


def _default_text(value):
    if value is None:
        return ""
    if isinstance(value, bool):
        return f"`{str(value).lower()}`"
    if value == "" or value in INSTRUMENTS():
        return f'`"{value}"`'
    return str(value)  # a description, e.g. "the field's name"


def schema_markdown():
    """The key tables of the README's "Data sets" section (Markdown)."""
    def rows(keys, field):
        head = "| key | type | default | changes results | read by | meaning |\n|---|---|---|---|---|---|"
        lines = [head]
        for k in keys:
            kind = k.type if k.type != "choice" else " / ".join(f"`{c}`" for c in k.allowed())
            default = "**required**" if k.required else _default_text(k.default)
            where = f" ({', '.join(k.kinds)} only)" if field and k.kinds else ""
            lines.append(f"| `{k.name}` | {kind}{where} | {default} | {'yes' if k.results else ''} | "
                         f"{k.reads} | {k.doc} |")
        return "\n".join(lines)
    return ("Top level:\n\n" + rows(TOP_KEYS, False) + "\n\nEach `[[fields]]` entry:\n\n"
            + rows(FIELD_KEYS, True) + "\n")
