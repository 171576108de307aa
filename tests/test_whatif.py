"""ksbcore.whatif against closed forms (Gaussians give exact weighted moments)."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from ksbcore.whatif import weighted_ellipticity, what_if


def test_weighted_ellipticity_closed_form():
    # Round weight omega on a Gaussian of size d and ellipticity e along x:
    # e_w = e / [1 + (d / omega)^2 (1 - e^2)] (section "validity").
    d, e, omega = 1.7, 0.4, 2.3
    S = d**2 * np.diag([1 + e, 1 - e])
    e1, e2 = weighted_ellipticity(S, omega)
    expected = e / (1 + (d / omega) ** 2 * (1 - e**2))
    assert abs(e1 - expected) < 1e-12, f"e1 = {e1}, closed form {expected}"
    assert e2 == 0.0


@pytest.mark.parametrize("kw", [
    dict(d=1.5),
    dict(d=3.0, e_gal=(0.3, -0.2), e_psf=(-0.04, 0.06), gamma=(0.0, 0.04)),
    dict(d=2.0, phi=[[0.011, 0.006], [0.006, 0.011]]),
])
def test_stages_match_the_exact_gaussian(kw):
    out = what_if(**kw)
    t = out["stages"]
    assert list(t["stage"]) == ["raw", "d", "d,a", "d,a,i"]
    assert np.all(t["flags"] == 0), list(t["flags"])
    # raw and d: only sampling at pixel centres separates measurement and truth
    # (< 1e-6 for d' > 1.5 px); a and i: the anisotropic correction is exact to
    # first order in P^a, its second-order residual is ~1e-4 at |e^p| ~ 0.07
    # (ksbcore.correct docstring), the camera correction to first order in phi.
    for comp in ("e1", "e2"):
        measured, ideal = np.asarray(t[comp]), np.asarray(t[comp + "_ideal"])
        assert_allclose(measured[:2], ideal[:2], rtol=0, atol=2e-4,
                        err_msg=f"{comp}: measured {measured} ideal {ideal}")
        assert_allclose(measured[2:], ideal[2:], rtol=0, atol=3e-4,
                        err_msg=f"{comp}: measured {measured} ideal {ideal}")


def test_comb_model_limits():
    # eq:comb after d,a for a round galaxy is [1 - (g/d')^2] 2 gamma; after d,a,i it is 2 gamma
    # to first order (e of L L^T, exactly 2 g / (1 + g^2)).
    gamma, g = 0.05, 0.9
    out = what_if(2.0, gamma=(gamma, 0.0), g=g, e_psf=(0.0, 0.0))
    t = out["stages"]
    dprime = out["dprime"]
    expected = (1 - (g / dprime) ** 2) * 2 * gamma / (1 + gamma**2)
    assert abs(t["e1_comb"][2] - expected) < 1e-12, f"{t['e1_comb'][2]} vs {expected}"
    assert abs(t["e1_comb"][3] - 2 * gamma / (1 + gamma**2)) < 1e-12
    assert out["image"].shape[0] == out["image"].shape[1]
