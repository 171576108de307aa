"""Parameters declared once (ksbcore.params): validation, cache keys and the
CLI options all come from the field declarations."""

import dataclasses

import pytest
from astropy.table import Table

from ksbcore import params as P
from ksbcore.cli import _parser, _params_from_args, main
from ksbcore.errors import DataError


def test_every_field_has_metadata_in_a_known_group_and_product():
    for name, spec in P.specs().items():
        assert spec.group in P.GROUPS, name
        assert spec.affects in P.PRODUCTS, name
        assert spec.label and spec.help, name
        default = getattr(P.Params(), name)
        if spec.allowed() is not None:
            assert default in spec.allowed(), name


def test_validation_names_every_problem():
    with pytest.raises(DataError) as info:
        P.Params(weight_rule="area", omega_star=0.0, fit_order=2.5, radial_bins=0, method="magic")
    message = str(info.value)
    for name in ("weight_rule", "omega_star", "fit_order", "radial_bins", "method"):
        assert name in message, message
    assert message.count(";") == 4, message
    with pytest.raises(DataError, match="small_range"):
        P.Params(small_range=(1.5, 1.0))
    with pytest.raises(DataError, match="e_max"):
        P.Params(e_max=float("nan"))
    # inf keeps every star; None switches the clipping off
    assert P.Params(star_max_contamination=float("inf"), clip_sigma=None).clip_sigma is None


def test_values_become_canonical_and_hashable():
    p = P.Params(star_fields=["M4"], chips=[4, 2], small_range=[1, 1.4], fit_order=3.0)
    assert p.star_fields == ("M4",) and p.chips == (4, 2) and p.small_range == (1.0, 1.4)
    assert p.fit_order == 3 and isinstance(p.fit_order, int)
    assert hash(p) == hash(dataclasses.replace(p)) and p == dataclasses.replace(p)


def test_cache_keys_follow_the_declared_products():
    base = P.Params()
    # a sample parameter changes no key but the samples'
    cheap = dataclasses.replace(base, e_max=0.7, radial_bins=4, large_min=2.0)
    for product in ("star_moments", "psf_stars", "psf_model", "galaxy_moments", "corrected"):
        assert cheap.key(product) == base.key(product), product
    assert cheap.key("samples") != base.key("samples")
    # the fit order changes the PSF model and the correction, not the measurements
    refit = dataclasses.replace(base, fit_order=3)
    assert refit.key("psf_model") != base.key("psf_model") and refit.key("corrected") != base.key("corrected")
    assert refit.key("star_moments") == base.key("star_moments")
    assert refit.key("galaxy_moments") == base.key("galaxy_moments")
    # omega_fixed matters only with the fixed rule
    assert dataclasses.replace(base, omega_fixed=3.0).key("galaxy_moments") == base.key("galaxy_moments")
    fixed = dataclasses.replace(base, weight_rule="fixed")
    assert dataclasses.replace(fixed, omega_fixed=3.0).key("galaxy_moments") != fixed.key("galaxy_moments")
    # resolved values replace the given ones
    assert dict(base.key("psf_model", star_fields=("M4",)))["star_fields"] == ("M4",)


def test_expensive_is_what_re_measures_or_re_fits():
    expensive = {n for n, s in P.specs().items() if s.expensive}
    assert {"omega_star", "fit_order", "method", "distortion", "weight_rule", "chips"} <= expensive
    assert not expensive & {"e_max", "small_range", "large_min", "radial_bins", "shear_sample"}


def test_from_mapping_flat_and_grouped():
    p = P.from_mapping({"psf": {"fit_order": 3}, "e_max": 0.5})
    assert p.fit_order == 3 and p.e_max == 0.5
    with pytest.raises(DataError, match="not in group"):
        P.from_mapping({"psf": {"e_max": 0.5}})
    with pytest.raises(DataError, match="unknown parameter 'fit_ordr'"):
        P.from_mapping({"fit_ordr": 3})


def _cli_params(argv):
    return _params_from_args(_parser().parse_args(["run", "--out", "x", *argv]))


def test_cli_reaches_every_parameter():
    """Each parameter through --NAME and through --param gives the same Params
    (a non-default value of its kind)."""
    def other(name, spec, default):
        allowed = spec.allowed()
        if allowed:
            return next(v for v in allowed if v != default)
        if spec.allow_none:
            return None
        if spec.kind == "strs":
            return ("M4",)
        if spec.kind == "ints":
            return (2, 3)
        if spec.kind == "floats":
            return (1.1, 1.6)
        return default + 1

    defaults = P.Params()
    for name, spec in P.specs().items():
        value = other(name, spec, getattr(defaults, name))
        text = "none" if value is None else ",".join(map(str, value)) if isinstance(value, tuple) else str(value)
        by_option = _cli_params([f"--{name.replace('_', '-')}", text])
        by_param = _cli_params(["--param", f"{name}={text}"])
        assert getattr(by_option, name) == value and by_option == by_param, (name, value)


def test_cli_parameter_file_then_param_then_option(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text('e_max = 0.8\n[psf]\nfit_order = 3\nclip_sigma = 4.0\n')
    p = _cli_params(["--params", str(path), "--param", "fit_order=4", "--param", "e_max=0.6", "--e-max", "0.7"])
    assert (p.fit_order, p.clip_sigma, p.e_max) == (4, 4.0, 0.7)


def test_cli_bad_parameter_is_one_line(tmp_path, capsys):
    for argv in (["--param", "fit_order=three"], ["--param", "nope=1"], ["--param", "fit_order"],
                 ["--method", "magic"]):
        assert main(["run", "--out", str(tmp_path / "o"), *argv]) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "error" in err, err
    bad = tmp_path / "bad.toml"
    bad.write_text("fit_order = \n")
    assert main(["run", "--out", str(tmp_path / "o"), "--params", str(bad)]) == 2
    assert "TOML" in capsys.readouterr().err


def test_cli_runs_without_camera_distortion(tiny_dataset, tmp_path):
    out = tmp_path / "out"
    assert main(["run", "--data", str(tiny_dataset), "--out", str(out), "--distortion", "none",
                 "--param", "fit_order=3", "--quiet"]) == 0
    stats = Table.read(out / "stats.ecsv")
    assert stats.meta["params"]["distortion"] == "none" and stats.meta["params"]["fit_order"] == 3


def test_every_parameter_reaches_the_dashboard_state():
    """A Params field needs no edit of the dashboard to be in its state (and URL):
    the state's parameters are generated from the declarations."""
    from dashboard.state import EXPENSIVE, PIPELINE_PARAMETERS, DashboardState

    state = DashboardState()
    for name, spec in P.specs().items():
        if name == "star_fields":
            continue
        assert name in state.param and name in PIPELINE_PARAMETERS, name
        assert (name in EXPENSIVE) == spec.expensive, name
    state.param.update(clip_sigma=None, shear_sample="small", star_snr_min=50.0)
    params = state.to_params()
    assert (params.clip_sigma, params.shear_sample, params.star_snr_min) == (None, "small", 50.0)
