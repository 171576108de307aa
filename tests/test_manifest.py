"""The manifest schema (ksbcore.manifest): no coercion, one-line errors naming
file, field and key, unique names, paths inside the data set, warnings for
missing keys that change results; property-based tests of the parser."""

import math
import shutil
import tomllib

import numpy as np
import pytest
from astropy.table import Table
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ksbcore import io
from ksbcore.errors import DataError
from astropy.io import fits

from ksbcore.manifest import (FIELD_KEYS, TOP_KEYS, catalogue_columns, dataset_warnings, parse_manifest,
                              schema_markdown)

GOOD_FIELD = "[[fields]]\nname = 'M4'\nkind = 'stars'\nimage = 's.fits'\ncatalogue = 's.ecsv'\nsaturation_dn = 4000.0\n"
GALAXY = "[[fields]]\nname = 'p01'\nkind = 'galaxies'\npointing = '01'\nimage = 's.fits'\ncatalogue = 's.ecsv'\n"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("manifest_files")
    io.write_chip_images(root / "s.fits", {2: np.zeros((8, 8))})
    io.write_table(Table({"x": [1.0], "y": [1.0], "chip": [2]}), root / "s.ecsv")
    return root


def _dataset(tmp_path, files, text):
    for name in ("s.fits", "s.ecsv"):
        if not (tmp_path / name).exists():
            shutil.copy(files / name, tmp_path / name)
    (tmp_path / "dataset.toml").write_text(text)
    return tmp_path


#: (manifest text, words the one-line error must hold)
BAD_MANIFESTS = [
    ("simulated = 'no'\n" + GOOD_FIELD, ["simulated", "true or false", "'no'"]),
    ("simulated = 0\n" + GOOD_FIELD, ["simulated", "true or false"]),
    (GOOD_FIELD + "one_based = 'false'\n", ["field 1 (M4)", "one_based", "'false'"]),
    (GOOD_FIELD + "one_based = 1\n", ["one_based", "true or false"]),
    (GALAXY.replace("'01'", "2"), ["field 1 (p01)", "pointing", 'quote it']),
    (GALAXY.replace("'01'", "1.5"), ["pointing", "string"]),
    (GOOD_FIELD.replace("'s.fits'", "42"), ["image", "a path", "42"]),
    (GOOD_FIELD.replace("'s.fits'", "''"), ["image", "file path"]),
    (GOOD_FIELD.replace("'s.fits'", "'../../etc/passwd'"), ["image", "leaves the data set"]),
    (GOOD_FIELD.replace("'s.fits'", "'sub/../../s.fits'"), ["image", "leaves the data set"]),
    (GOOD_FIELD.replace("'s.ecsv'", "['s.ecsv']"), ["catalogue", "array"]),
    ("truth = 5\n" + GOOD_FIELD, ["truth", "a path", "5"]),
    ("truth = 'gone.ecsv'\n" + GOOD_FIELD, ["truth", "not found"]),
    ("name = 3\n" + GOOD_FIELD, ["key name", "string"]),
    ("name = ''\n" + GOOD_FIELD, ["key name", "non-empty"]),
    ("instrument = 'ACS'\n" + GOOD_FIELD, ["instrument", "WFPC2"]),
    ("seed = 1.5\n" + GOOD_FIELD, ["seed", "integer"]),
    (GOOD_FIELD + GOOD_FIELD, ["field 2 (M4)", "repeats field 1", "unique"]),
    (GALAXY + GALAXY.replace("name = 'p01'", "name = 'p02'"), ["field 2 (p02)", "pointing '01'", "unique"]),
    (GALAXY + GALAXY.replace("name = 'p01'", "name = '01'").replace("pointing = '01'\n", ""),
     ["pointing '01'", "unique"]),
    (GOOD_FIELD.replace("4000.0", "'4000'"), ["saturation_dn", "a number"]),
    (GOOD_FIELD.replace("4000.0", "-1.0"), ["saturation_dn", "positive"]),
    (GOOD_FIELD.replace("4000.0", "nan"), ["saturation_dn", "finite"]),
    (GOOD_FIELD.replace("4000.0", "inf"), ["saturation_dn", "finite"]),
    (GOOD_FIELD.replace("4000.0", "true"), ["saturation_dn", "a number"]),
    (GOOD_FIELD + "focus_um = '-1.5'\n", ["focus_um", "a number"]),
    (GOOD_FIELD.replace("'stars'", "'star'"), ["kind 'star'", "stars"]),
    (GOOD_FIELD.replace("'stars'", "1"), ["kind", "string", "integer"]),
    (GOOD_FIELD.replace("name = 'M4'", "name = 4"), ["field 1", "key name", "string"]),
    (GOOD_FIELD.replace("name = 'M4'\n", ""), ["field 1", "lacks name"]),
    (GOOD_FIELD + "pointing = '01'\n", ["pointing", "galaxies fields"]),
    ("fields = 3\n", ["fields", "[[fields]]"]),
    ("fields = []\n", ["no [[fields]]"]),
    ("kind = 'stars'\n" + GOOD_FIELD, ["kind", "belongs inside"]),
    ("name = 'x'\n", ["no [[fields]]"]),
    ("name = [\n", ["invalid TOML"]),
    ("name = 'a'\nname = 'b'\n" + GOOD_FIELD, ["invalid TOML"]),
]


@pytest.mark.parametrize("text, words", BAD_MANIFESTS)
def test_bad_manifests_are_one_line_errors_naming_file_field_and_key(tmp_path, files, text, words):
    directory = _dataset(tmp_path, files, text)
    with pytest.raises(DataError) as info:
        io.load_dataset(directory)
    message = str(info.value)
    assert "\n" not in message and "dataset.toml" in message, message
    for word in words:
        assert word in message, (word, message)


def test_good_manifest_types_are_kept_exactly(tmp_path, files):
    directory = _dataset(tmp_path, files, "simulated = false\n" + GOOD_FIELD + "one_based = true\n" + GALAXY
                         + "custom_note = 'mine'\n")
    ds = io.load_dataset(directory)
    assert ds.simulated is False and ds.instrument == "WFPC2"
    stars, galaxies = ds.fields
    assert stars.meta["one_based"] is True and stars.meta["saturation_dn"] == 4000.0
    assert galaxies.meta["pointing"] == "01" and galaxies.meta["custom_note"] == "mine"
    assert len(ds.warnings) == 1 and "unknown key custom_note" in ds.warnings[0]
    cat = stars.read_catalogue()
    assert cat["x"][0] == 0.0  # one_based honoured: 1 -> 0


def test_absolute_paths_are_allowed(tmp_path, files):
    text = GOOD_FIELD.replace("'s.fits'", repr(str(files / "s.fits")))
    ds = io.load_dataset(_dataset(tmp_path, files, text))
    assert ds.fields[0].image == files / "s.fits"


def test_a_typo_of_a_key_is_reported(tmp_path, files):
    text = GOOD_FIELD.replace("saturation_dn", "saturaton_dn")
    ds = io.load_dataset(_dataset(tmp_path, files, text))
    lines = dataset_warnings(ds)
    assert any("did you mean saturation_dn" in line for line in lines), lines
    assert any("no saturation_dn" in line and "M4" in line for line in lines), lines


def test_missing_saturation_warns_unless_the_header_has_it(tmp_path, files):
    ds = io.load_dataset(_dataset(tmp_path, files, GOOD_FIELD.replace("saturation_dn = 4000.0\n", "")))
    (line,) = dataset_warnings(ds)
    assert "saturated stars are not rejected" in line and "\n" not in line
    io.write_chip_images(tmp_path / "h.fits", {2: np.zeros((8, 8))}, header={"SATURATE": 4000.0})
    text = GOOD_FIELD.replace("saturation_dn = 4000.0\n", "").replace("'s.fits'", "'h.fits'")
    (tmp_path / "dataset.toml").write_text(text)
    assert dataset_warnings(io.load_dataset(tmp_path)) == []


def test_a_pointing_missing_from_the_truth_is_reported(tmp_path, files):
    io.write_table(Table({"pointing": ["01"], "chip": [2], "gamma1_true": [0.01], "gamma2_true": [0.0]}),
                   tmp_path / "truth.ecsv")
    text = "truth = 'truth.ecsv'\n" + GOOD_FIELD + GALAXY.replace("'01'", "'1'")
    lines = dataset_warnings(io.load_dataset(_dataset(tmp_path, files, text)))
    assert any("pointing '1' is not in the truth table" in line and "'01'" in line for line in lines), lines
    (tmp_path / "dataset.toml").write_text("truth = 'truth.ecsv'\n" + GOOD_FIELD + GALAXY)
    lines = dataset_warnings(io.load_dataset(tmp_path))
    assert len(lines) == 1 and "no area column" in lines[0], lines  # s.ecsv has no area; the pointing matches


def test_catalogue_columns_come_from_the_header_as_a_full_read_gives_them(tmp_path):
    """The area warning reads only a catalogue's header: the same names, in order, as reading it whole,
    for ECSV (names with a space, a quoted name line) and for FITS (the first table HDU after an image)."""
    table = Table({"x": [1.0, 2.0], "y": [3.0, 4.0], "chip": [2, 3], "flux err": [0.5, 0.25], "area": [9.0, 1.0]})
    io.write_table(table, tmp_path / "c.ecsv")
    assert catalogue_columns(tmp_path / "c.ecsv") == Table.read(tmp_path / "c.ecsv").colnames == table.colnames
    fits.HDUList([fits.PrimaryHDU(np.zeros((4, 4))), fits.BinTableHDU(table[["chip", "area", "x"]]),
                  fits.BinTableHDU(table[["y"]])]).writeto(tmp_path / "c.fits")
    assert catalogue_columns(tmp_path / "c.fits") == ["chip", "area", "x"]
    assert Table.read(tmp_path / "c.fits", hdu=1).colnames == ["chip", "area", "x"]
    table.write(tmp_path / "comma.ecsv", format="ascii.ecsv", delimiter=",")
    assert catalogue_columns(tmp_path / "comma.ecsv") == Table.read(tmp_path / "comma.ecsv").colnames == table.colnames
    io.write_table(Table({"x": [], "y": []}), tmp_path / "empty.ecsv")  # no rows: the names all the same
    assert catalogue_columns(tmp_path / "empty.ecsv") == ["x", "y"]


def test_cli_run_prints_the_warning(tmp_path, files, capsys):
    from ksbcore import cli

    directory = _dataset(tmp_path, files, GOOD_FIELD.replace("saturation_dn = 4000.0\n", "") + "bogus = 1\n")
    cli.main(["run", "--data", str(directory), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err
    assert "warning:" in err and "no saturation_dn" in err and "unknown key bogus" in err


def test_sample_data_manifest_is_valid_and_quiet():
    ds = io.load_dataset(io.sample_data_path())
    assert ds.simulated is True and dataset_warnings(ds) == []


def test_schema_lists_every_key_the_sample_data_use():
    spec = tomllib.loads((io.sample_data_path() / "dataset.toml").read_text())
    known_top = {k.name for k in TOP_KEYS} | {"fields"}
    known_field = {k.name for k in FIELD_KEYS}
    assert set(spec) <= known_top
    assert set().union(*map(set, spec["fields"])) <= known_field
    text = schema_markdown()
    for key in known_field | known_top - {"fields"}:
        assert f"`{key}`" in text


# --- property-based: whatever the TOML values, a valid result of the exact types, or one line ------

_VALUES = st.one_of(st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True),
                    st.text(max_size=12), st.lists(st.integers(), max_size=2), st.just("s.fits"),
                    st.just("01"), st.sampled_from(["stars", "galaxies", "model_psf", "WFPC2"]))
_TYPES = {"bool": (bool,), "number": (int, float), "int": (int,), "str": (str,), "choice": (str,)}


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(top=st.dictionaries(st.sampled_from([k.name for k in TOP_KEYS] + ["extra"]), _VALUES, max_size=4),
       field=st.dictionaries(st.sampled_from([k.name for k in FIELD_KEYS] + ["extra"]), _VALUES, max_size=8),
       n=st.integers(1, 3))
def test_parser_never_coerces(tmp_path, top, field, n):
    base = {"name": "a", "kind": "stars", "image": "s.fits", "catalogue": "s.ecsv"}
    fields = []
    for i in range(n):
        entry = {**base, **field}
        if i:
            entry["name"] = f"{entry['name']}{i}"
        fields.append(entry)
    spec = dict(top, fields=fields)
    try:
        parsed_top, parsed_fields, _ = parse_manifest(spec, tmp_path / "dataset.toml", tmp_path)
    except DataError as exc:
        assert "\n" not in str(exc) and "dataset.toml" in str(exc)
        return
    schema = {**{("top", k.name): k for k in TOP_KEYS}, **{("field", k.name): k for k in FIELD_KEYS}}
    checks = [("top", k, v, parsed_top[k]) for k, v in top.items() if k != "extra"]
    checks += [("field", k, fields[0][k], parsed_fields[0][k]) for k in fields[0] if k != "extra"]
    for where, name, given_value, parsed in checks:
        key = schema[(where, name)]
        if key.type == "path":
            assert isinstance(given_value, str) and parsed == tmp_path / given_value
            continue
        assert parsed is given_value or parsed == given_value  # no coercion: the value itself
        assert isinstance(parsed, _TYPES[key.type]) and (key.type in ("bool",) or not isinstance(parsed, bool))
        if key.type in ("number", "int"):
            assert math.isfinite(parsed)
    names = [f["name"] for f in parsed_fields]
    assert len(set(names)) == len(names)


_TEXT = st.text(st.characters(blacklist_categories=("Cs",)), max_size=20)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(name=_TEXT.filter(str.strip), description=_TEXT, simulated=st.booleans(),
       extra=st.one_of(st.floats(allow_nan=False), st.integers(-2**62, 2**62), _TEXT, st.booleans(),
                       st.floats(allow_nan=False).map(np.float64), st.integers(-2**62, 2**62).map(np.int64)),
       saturation=st.floats(1e-3, 1e9))
def test_write_manifest_then_load_dataset_round_trips(tmp_path, files, name, description, simulated, extra,
                                                       saturation):
    directory = tmp_path / "rt"
    directory.mkdir(exist_ok=True)
    for f in ("s.fits", "s.ecsv"):
        if not (directory / f).exists():
            shutil.copy(files / f, directory / f)
    io.write_manifest(directory, {"name": name, "description": description, "simulated": simulated, "fields": [
        {"name": name, "kind": "stars", "image": "s.fits", "catalogue": "s.ecsv", "saturation_dn": saturation,
         "note": extra}]}, overwrite=True)
    ds = io.load_dataset(directory)
    assert (ds.name, ds.description, ds.simulated) == (name, description, simulated)
    (field,) = ds.fields
    assert field.name == name and field.meta["saturation_dn"] == saturation
    assert field.meta["note"] == extra
    assert isinstance(field.meta["note"], (bool if isinstance(extra, (bool, np.bool_)) else
                                            str if isinstance(extra, str) else
                                            int if isinstance(extra, (int, np.integer)) else float))
