"""The second-order pixel-noise bias of the shear estimator, per galaxy (``noise_bias="second_order"``).

Why
    The estimator ``gamma = <e> / G`` (eq:gamma_epsilon) with ``G = <G_i>``,
    ``G_i = 2 - e^2 - lambda/2 - e . mu / 2`` (eq:epsilon_gamma), is built from
    quantities that are *non-linear* in the pixels: ratios of weighted sums
    (eq:epsilon_def and the spinors of section "rotations"), products of such
    ratios (``e^2``, ``e . mu``), all taken about a centroid (eq:centroid)
    that is itself fitted to the noisy pixels.  A pair of noise realisations
    ``+n, -n`` cancels every term odd in the noise; what is left in the mean
    at S/N 20 is the second-order term, a bias of ``<e>`` of +1% to +3% and
    of ``G`` of +3% to +5% (``validation/noise_bias.py``), i.e. ``m`` of -1%
    to -2%.

Derivation (every galaxy at once; no fit)
    Let ``S_ab(c) = sum_m d[m] x^a y^b g(x)``, ``x = m - c``, ``g = exp(-|x|^2 /
    2 omega^2)`` (eq:w_Gaussian up to its constant, which cancels in every
    ratio), be the weighted sums of the stamp ``d`` (for the exact method the
    deconvolved stamp of :mod:`ksbcore.exact`) about the centre ``c``.  With
    ``c`` held fixed they are linear in the pixels: noise ``n_ab`` with
    covariance ``C`` (for white pixel noise ``sigma^2`` through the
    deconvolution, ``C_{ab,cd} = sigma^2 S^-2 sum_nu phi_ab^ conj(phi_cd^) /
    |p^|^2``, Parseval, as the errors of :func:`ksbcore.measure_deconvolved`).
    The terms of the estimator are functions of the 9 sums
    ``s = (S_00, S_20, S_11, S_02, S_40, S_31, S_22, S_13, S_04)``:

    .. math::
        e_1 = \\frac{S_{20} - S_{02}}{T},\\; e_2 = \\frac{2 S_{11}}{T},\\;
        \\lambda = \\frac{S_{40} + 2 S_{22} + S_{04}}{T \\omega^2},\\;
        \\mu_1 = \\frac{S_{04} - S_{40}}{T \\omega^2},\\;
        \\mu_2 = \\frac{-2 (S_{31} + S_{13})}{T \\omega^2},\\qquad T = S_{20} + S_{02}

    (eq:epsilon_def; lambda, mu of section "rotations": the flux cancels), each
    a ratio ``u = a . s / T`` with gradient ``g_u = (a - u t) / T`` and Hessian
    ``-(g_u t^T + t g_u^T) / T`` (``t`` the vector of ``T``); ``e^2`` and
    ``e . mu`` by the product rule.  For any such ``F(s)`` the expectation over
    the noise to second order is

    .. math::
        E[F(\\hat s)] = F(s) + \\nabla F \\cdot E[\\Delta s^{(2)}]
            + \\tfrac12 \\sum_{ij} H_{ij} \\,\\mathrm{Cov}(\\Delta s^{(1)})_{ij},

    where ``Delta s`` is the change of the sums *about the measured centroid*
    ``c^ = c + delta``, which solves ``S_10 = S_01 = 0`` (eq:centroid).
    Moving the centre is a linear map on the sums: ``d S_ab / d c_x = S_(a+1)b
    / omega^2 - a S_(a-1)b`` (``D_x``; ``D_y`` alike), so with ``A_ij = (D_j
    S)_(dipole i)``:

    * ``delta^(1) = -A^-1 n_D`` (``n_D`` the dipole sums' noise), ``Cov(delta)
      = A^-1 C_DD A^-T``;
    * ``Delta s^(1) = n_T + (D S)_T delta^(1)``: the covariance of the sums
      including the centroid's noise, ``L C L^T``, ``L = [1, -(D S)_T A^-1]``;
    * ``E[Delta s^(2)]_f = (D S)_f . E[delta^(2)] + sum_j E[(D_j n)_f
      delta_j^(1)] + 1/2 sum_jk (D_j D_k S)_f Cov(delta)_jk``, with
      ``E[(D_j n)_f delta_j] = -sum_l (A^-1)_jl Cov((D_j n)_f, n_(D l))`` and
      ``E[delta^(2)] = -A^-1 (sum_j E[(D_j n)_D delta_j] + 1/2 sum_jk (D_j D_k
      S)_D Cov(delta)_jk)`` from the dipole condition at second order.

    That needs the image sums to 6th order and the noise covariance of the
    sums to 5th order.  The corrected terms are ``F(s^) - bias(s^)``: the bias
    evaluated at the measured sums differs from the true one at ``O(sigma^4)``
    (its own noise averages out over a sample).  Per galaxy the result is the
    bias of ``e1``, ``e2`` and of ``G_i``; the shear subtracts their means
    (:func:`ksbcore.shear.shear` with ``noise_bias="second_order"``).  With
    zero noise ``C = 0`` and every bias is exactly zero.

What it does not include, and where it is not enough
    Terms beyond second order, the noise of the PSF model, a selection of
    galaxies by their noisy values (flags, ``|e| < e_max``), and the
    camera-distortion stage's own change of the bias (first order in
    ``phi``, ~1e-3 of it).  The expansion's parameter is the relative noise
    of the deconvolved moments, which the deconvolution raises for galaxies
    not much larger than the PSF.  Measured on the six WFPC2 PSFs A-F
    (``python validation/grid_summary.py --runs nb``, results
    ``shear_recovery_nb.ecsv``: ``built``, S/N 20, 8 pairs of realisations,
    one noise stamp per galaxy for the four shears, both PSF orientations;
    ``noise_bias_A_*_corrected.ecsv`` splits PSF A):

    * large galaxies (d' 1.8-2.2): ``m(S/N 20) - m(noiseless)`` from -0.7% ..
      -1.9% to -0.38% .. +0.25% (mean +0.03%, errors <= 0.23%): the goal of
      1% is met on every PSF;
    * small galaxies (d' 1.1-1.3): from -1.5% .. -4.8% to -0.9% .. -3.9%
      (mean -3.0% -> -2.2%, errors 0.3%-1.4%): not met.  On PSF A both halves
      over-correct: ``G``'s correction by ~1% (``corrected: G`` +0.8%,
      +1.0%), ``e``'s by 2-5% (``corrected: e`` -2.0% to -3.6% where the
      uncorrected ``<e>`` was +0.4% to +1.9% high), i.e. the second-order
      term over-predicts the bias there, and the flags of the noisy small
      galaxies (``total - common``, -0.3% to -0.6%) are not corrected;
    * the same happens with the closed forms (tests/test_noise_bias.py's
      Gaussians, PSF sigma 1 px, omega 2 px, S/N 20): at galaxy sigma 1.5 px
      the correction leaves -0.05% on ``G`` and 0.0% on ``<e>/G``; at 1.2 px
      -0.16% and -0.2%; at 1.0 px it over-corrects ``G`` by 0.9% and ``<e>``
      by 1.1%-2.8%, with the centre held fixed too (only the ratios' terms:
      -0.9% on G, -1.3% on e), so it is the expansion, not the centroid's part.
      There the deconvolved ``T`` has a relative noise of 21% (12% at 1.5 px)
      and the bias estimate ``b(s^)`` is itself biased at relative
      ``O(Var T / T^2)``; the next term of the series (``F - b + H_b : C / 4``,
      unbiased to fourth order for Gaussian sums, ``H_b`` by central
      differences over the 9 sums) turns the residuals to +1.0% (e) and +0.6%
      (G): the series does not converge fast enough there to help, so it is
      not used.

    ``noise_bias="renoise"`` (:mod:`ksbcore.renoise`) measures the same
    columns without the series, by re-noising the pixels and extrapolating
    to zero noise; where it too leaves the small galaxies short (the
    selection by the noisy data's flags) is measured there.
"""

import numpy as np

from .errors import DataError
from .exact_kernels import axis_profiles
from .renoise import RENOISE_SEED, RENOISE_STEPS
from .selection_response import SELECTION_STEP

__all__ = ["NOISE_BIAS_COLUMNS", "CORRECTIONS", "per_galaxy", "in_effect", "bias_columns", "BIAS_NAMES", "MONOMIALS", "TERMS", "index", "axis_transforms",
           "fourier_sums", "fourier_noise_covariance", "second_order_bias", "deconvolved_bias", "correction_name",
           "describe"]

#: Highest order of the image sums the centroid's second-order terms need.
SUM_ORDER = 6
#: Highest order of the noise covariance they need.
COV_ORDER = 5
#: Monomials ``(a, b)`` of ``x^a y^b``, by total order then decreasing ``a``.
MONOMIALS = tuple((n - b, b) for n in range(SUM_ORDER + 1) for b in range(n + 1))
_INDEX = {m: k for k, m in enumerate(MONOMIALS)}
#: The sums the estimator's terms are built from (flux, quadrupole, fourth order).
TERMS = ((0, 0), (2, 0), (1, 1), (0, 2), (4, 0), (3, 1), (2, 2), (1, 3), (0, 4))
_DIPOLE = ((1, 0), (0, 1))
#: Names of the biases returned, per galaxy.
BIAS_NAMES = ("e1", "e2", "G")
#: Their columns in a measured table (:func:`ksbcore.measure_deconvolved` with ``noise_bias=True``).
NOISE_BIAS_COLUMNS = tuple(f"{name}_noise_bias" for name in BIAS_NAMES)
#: Values of ``Params.noise_bias`` and of :func:`ksbcore.shear.shear`'s ``noise_bias``: ``"renoise"``
#: measures the same columns by re-noising the pixels (:mod:`ksbcore.renoise`); ``"renoise_selection"``
#: subtracts those and adds the selection's response to shear to ``G`` (:mod:`ksbcore.selection_response`).
CORRECTIONS = ("none", "second_order", "renoise", "renoise_selection")
#: The per-galaxy columns each correction subtracts are measured as (:func:`per_galaxy`).
_PER_GALAXY = {"renoise_selection": "renoise"}


def per_galaxy(correction):
    """How the per-galaxy columns of ``correction`` (one of :data:`CORRECTIONS`) are measured:
    ``"renoise"`` for ``"renoise_selection"``, whose selection response is a property of the
    sample, not of a galaxy; the correction itself otherwise."""
    return _PER_GALAXY.get(correction, correction)


def correction_name(noise_bias):
    """``noise_bias`` of :func:`ksbcore.measure_deconvolved` as one of :data:`CORRECTIONS`
    (``True`` is ``"second_order"``, ``False`` ``"none"``); a one-line error for another value."""
    if noise_bias is True or noise_bias is False:
        return "second_order" if noise_bias else "none"
    if noise_bias not in CORRECTIONS:
        raise DataError(f"noise_bias: expected one of {', '.join(CORRECTIONS)}, got {noise_bias!r}")
    return noise_bias


def describe(correction, seed=None):
    """One line for a product's metadata: what ``correction`` subtracted (and the seed of ``"renoise"``)."""
    if correction == "renoise_selection":
        return (describe("renoise", seed) + f"; and the selection's response to shear R_S (step d = "
                f"{SELECTION_STEP:g}, ksbcore.selection_response) added to G")
    if correction == "renoise":
        where = f"seed {seed}" if seed is not None else f"seed (RENOISE_SEED={RENOISE_SEED}, chip)"
        return (f"renoise: each galaxy's pixel-noise bias of e and G_i, extrapolated to zero noise from copies "
                f"with added variance {', '.join(f'{k:g}' for k in RENOISE_STEPS)} sigma^2 ({where}; "
                "ksbcore.renoise), subtracted")
    return f"{correction}: each galaxy's second-order pixel-noise bias of e and G_i subtracted (ksbcore.noise_bias)"


def in_effect(params):
    """The correction a :class:`ksbcore.params.Params` asks for where it applies (method
    ``"exact"``, the only one that measures the biases), else ``"none"``."""
    return params.noise_bias if params.is_active("noise_bias") else "none"


def bias_columns(table, correction):
    """The columns of :data:`NOISE_BIAS_COLUMNS` of ``table`` (name -> column) that
    ``correction`` subtracts: none for ``"none"``; a one-line :class:`~ksbcore.errors.DataError`
    naming those the galaxies lack."""
    if correction == "none":
        return {}
    missing = [c for c in NOISE_BIAS_COLUMNS if c not in table.colnames]
    if missing:
        raise DataError(f"noise_bias={correction!r}: the galaxies lack {', '.join(missing)} (measured with "
                        "method='exact' and noise_bias)")
    return {c: table[c] for c in NOISE_BIAS_COLUMNS}


def index(a, b):
    """Position of ``x^a y^b`` in :data:`MONOMIALS`."""
    return _INDEX[(a, b)]


def _shift_operators():
    """``D_x = U_x / omega^2 - L_x`` (and y): the derivative of the sums with respect to the centre."""
    n = len(MONOMIALS)
    up = np.zeros((2, n, n))
    down = np.zeros((2, n, n))
    for k, (a, b) in enumerate(MONOMIALS):
        for axis, (da, db), p in ((0, (1, 0), a), (1, (0, 1), b)):
            if (a + da, b + db) in _INDEX:
                up[axis, k, _INDEX[(a + da, b + db)]] = 1.0
            if p > 0:
                down[axis, k, _INDEX[(a - da, b - db)]] = p
    return up, down


_UP, _DOWN = _shift_operators()


def axis_transforms(nu, omega, order=SUM_ORDER):
    """Real factors ``r_p(nu)`` of the transforms ``i^p r_p`` of ``x^p exp(-x^2 / 2 omega^2)``,
    ``p = 0..order`` (to 6th order by default): :func:`ksbcore.exact_kernels.axis_profiles`, the
    profiles the moments are summed with; ``(G, order + 1, len(nu))``."""
    return axis_profiles(nu, omega, order)


def fourier_sums(spectra, band, u, v, omega):
    """Image sums ``S_ab`` of :data:`MONOMIALS` about ``(u, v)`` (stamp pixels), from the stamps'
    spectra on a :class:`ksbcore.exact_kernels.Band` (as :func:`ksbcore.exact_kernels.fourier_moments`
    sums them, to 6th order, in double precision); ``(G, len(MONOMIALS))``."""
    rx, ry = axis_transforms(band.nu_x, omega), axis_transforms(band.nu_y, omega)
    p = np.arange(SUM_ORDER + 1)
    ax = np.conj(1j**p[None, :, None] * rx) * np.exp(2j * np.pi * u[:, None, None] * band.nu_x[None, None, :])
    by = np.conj(1j**p[None, :, None] * ry) * np.exp(2j * np.pi * v[:, None, None] * band.nu_y[None, None, :])
    ax = ax * band.twice
    grid = np.matmul(np.matmul(by, spectra.astype(complex)), np.swapaxes(ax, 1, 2)).real / band.S**2
    return np.stack([grid[:, b, a] for a, b in MONOMIALS], 1)


def fourier_noise_covariance(inverse_power, omega, sigma2, band):
    """Covariance of the noise of the sums ``S_ab`` (``a + b <=`` :data:`COV_ORDER`) for white pixel
    noise ``sigma2`` through the deconvolution, ``sigma^2 S^-2 sum_nu phi_ab^ conj(phi_cd^) /
    |p^|^2`` (Parseval) with ``inverse_power = |p^|^-2`` ``(G or 1, rows, cols)`` on the band's
    half plane; ``(G, len(MONOMIALS), len(MONOMIALS))``, zero beyond :data:`COV_ORDER`."""
    omega = np.atleast_1d(np.asarray(omega, float))
    G = omega.size
    rx, ry = axis_transforms(band.nu_x, omega, COV_ORDER), axis_transforms(band.nu_y, omega, COV_ORDER)
    low = [k for k, (a, b) in enumerate(MONOMIALS) if a + b <= COV_ORDER]
    # a real PSF's |p^|^2 is even in nu: pairs of odd total order have zero covariance
    pairs = [(i, j) for i in low for j in low if j >= i and (sum(MONOMIALS[i]) + sum(MONOMIALS[j])) % 2 == 0]
    ia = np.array([MONOMIALS[i][0] for i, _ in pairs])
    ib = np.array([MONOMIALS[i][1] for i, _ in pairs])
    ja = np.array([MONOMIALS[j][0] for _, j in pairs])
    jb = np.array([MONOMIALS[j][1] for _, j in pairs])
    X = rx[:, ia] * rx[:, ja] * band.twice  # (G, pairs, cols)
    Y = ry[:, ib] * ry[:, jb]  # (G, pairs, rows)
    sums = np.einsum("gpr,grp->gp", Y, np.matmul(np.asarray(inverse_power, float), np.swapaxes(X, 1, 2)))
    # i^(a+b) conj(i^(c+d)) = i^((a+b) - (c+d)): real for the even totals kept
    sign = (-1.0) ** (((ia + ib) - (ja + jb)) // 2)
    values = sums * sign * (np.asarray(sigma2, float) / band.S**2)[:, None] * np.ones((G, 1))
    C = np.zeros((G, len(MONOMIALS), len(MONOMIALS)))
    rows = np.array([i for i, _ in pairs])
    cols = np.array([j for _, j in pairs])
    C[:, rows, cols] = values
    C[:, cols, rows] = values
    return C


def _ratio_terms(s, omega):
    """Values ``u`` (G, 5), gradients (G, 5, 9) and Hessians (G, 5, 9, 9) of e1, e2, lambda, mu1,
    mu2 as functions of the :data:`TERMS` sums ``s`` (G, 9) (module docstring)."""
    G = s.shape[0]
    w2 = np.asarray(omega, float) ** 2
    t = np.zeros(9)
    t[1] = t[3] = 1.0
    a = np.zeros((G, 5, 9))
    a[:, 0, 1], a[:, 0, 3] = 1.0, -1.0
    a[:, 1, 2] = 2.0
    a[:, 2, 4], a[:, 2, 6], a[:, 2, 8] = 1.0 / w2, 2.0 / w2, 1.0 / w2
    a[:, 3, 8], a[:, 3, 4] = 1.0 / w2, -1.0 / w2
    a[:, 4, 5], a[:, 4, 7] = -2.0 / w2, -2.0 / w2
    T = s @ t
    u = np.einsum("gki,gi->gk", a, s) / T[:, None]
    grad = (a - u[:, :, None] * t) / T[:, None, None]
    hess = -(grad[:, :, :, None] * t[None, None, None, :] + t[None, None, :, None] * grad[:, :, None, :]) \
        / T[:, None, None, None]
    return u, grad, hess


def _estimator_terms(s, omega):
    """Gradients (G, 3, 9) and Hessians (G, 3, 9, 9) of e1, e2 and ``G_i = 2 - e^2 - lambda/2 -
    e . mu / 2`` (eq:epsilon_gamma) in the :data:`TERMS` sums."""
    u, g, h = _ratio_terms(s, omega)
    e1, e2, mu1, mu2 = u[:, 0], u[:, 1], u[:, 3], u[:, 4]

    def outer(i, j):
        return g[:, i, :, None] * g[:, j, None, :]

    grad_G = (-2 * e1[:, None] * g[:, 0] - 2 * e2[:, None] * g[:, 1] - 0.5 * g[:, 2]
              - 0.5 * (mu1[:, None] * g[:, 0] + e1[:, None] * g[:, 3] + mu2[:, None] * g[:, 1]
                       + e2[:, None] * g[:, 4]))
    x = (slice(None), None, None)
    hess_G = (-2 * (outer(0, 0) + e1[x] * h[:, 0]) - 2 * (outer(1, 1) + e2[x] * h[:, 1]) - 0.5 * h[:, 2]
              - 0.5 * (outer(0, 3) + outer(3, 0) + mu1[x] * h[:, 0] + e1[x] * h[:, 3]
                       + outer(1, 4) + outer(4, 1) + mu2[x] * h[:, 1] + e2[x] * h[:, 4]))
    grad = np.stack([g[:, 0], g[:, 1], grad_G], 1)
    hess = np.stack([h[:, 0], h[:, 1], hess_G], 1)
    return grad, hess


def second_order_bias(sums, covariance, omega, *, centroid=True):
    """Second-order noise bias of ``e1, e2`` and ``G_i`` per galaxy, the centroid's noise included
    (module docstring).

    Parameters
    ----------
    sums : (G, len(MONOMIALS)) array
        Image sums ``S_ab`` about the measured centroid (to 6th order).
    covariance : (G, len(MONOMIALS), len(MONOMIALS)) array
        Noise covariance of the sums (to 5th order; :func:`fourier_noise_covariance`).
    omega : (G,) array
        Weight widths, pixels.
    centroid : bool
        False: the sums about a fixed centre (only the ratios' and products'
        Hessian terms, ``Delta s = n``), e.g. to see the centroid's share.

    Returns
    -------
    (G, 3) array
        ``E[F] - F`` for ``F = e1, e2, G_i``, to second order in the noise
        (NaN where the centroid's Jacobian is singular or the sums are not finite).
    """
    S = np.asarray(sums, float)
    C = np.asarray(covariance, float)
    w2 = np.asarray(omega, float) ** 2
    G = S.shape[0]
    D = _UP[None] / w2[:, None, None, None] - _DOWN[None]  # (G, 2, n, n)
    DS = np.einsum("gjab,gb->gja", D, S)  # (G, 2, n): d S / d c_j
    DDS = np.einsum("gjab,gkb->gjka", D, DS)  # (G, 2, 2, n): d^2 S / d c_j d c_k
    dip = [index(*m) for m in _DIPOLE]
    terms = [index(*m) for m in TERMS]
    A = np.swapaxes(DS[:, :, dip], 1, 2)  # A[i, j] = d S_dip_i / d c_j
    with np.errstate(invalid="ignore", divide="ignore"):
        det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
    ok = np.isfinite(det) & (det != 0) & np.all(np.isfinite(S), 1) & np.all(np.isfinite(C), (1, 2))
    out = np.full((G, 3), np.nan)
    if not ok.any():
        return out
    S, C, D, DS, DDS, A, w = S[ok], C[ok], D[ok], DS[ok], DDS[ok], A[ok], np.sqrt(w2[ok])
    Ainv = np.linalg.inv(A)
    C_DD = C[:, dip][:, :, dip]
    cov_delta = Ainv @ C_DD @ np.swapaxes(Ainv, 1, 2)
    # first order: the sums' noise with the centroid's, L = [1, -(D S)_T A^-1]
    B = np.swapaxes(DS[:, :, terms], 1, 2)  # (g, 9, 2)
    L = np.zeros((len(S), len(terms), len(MONOMIALS)))
    L[:, np.arange(len(terms)), terms] = 1.0
    L[:, :, dip] -= B @ Ainv
    cov1 = L @ C @ np.swapaxes(L, 1, 2)
    if not centroid:
        cov1 = C[:, terms][:, :, terms]
    # E[(D_j n)_f delta_j] = -sum_l (A^-1)_jl Cov((D_j n)_f, n_dip_l)
    DC = np.einsum("gjab,gbc->gjac", D, C[:, :, dip])  # (g, 2, n, 2): Cov((D_j n)_a, n_dip_l)
    cross = -np.einsum("gjl,gjal->ga", Ainv, DC)  # (g, n)
    curvature = 0.5 * np.einsum("gjka,gjk->ga", DDS, cov_delta)  # (g, n)
    mean_delta2 = -np.einsum("gij,gj->gi", Ainv, cross[:, dip] + curvature[:, dip])
    mean_ds2 = np.einsum("gja,gj->ga", DS, mean_delta2) + cross + curvature
    if not centroid:
        mean_ds2 = np.zeros_like(mean_ds2)
    grad, hess = _estimator_terms(S[:, terms], w)
    out[ok] = np.einsum("gki,gi->gk", grad, mean_ds2[:, terms]) + 0.5 * np.einsum("gkij,gij->gk", hess, cov1)
    return out


def deconvolved_bias(spectra, band, u, v, omega, inverse_power, sigma2):
    """:func:`second_order_bias` of deconvolved stamps (``spectra`` on ``band``, centroids ``u, v``
    in stamp pixels, ``inverse_power`` ``|p^|^-2``, ``sigma2`` the stamps' pixel variance):
    ``(G, 3)`` biases of ``e1, e2, G_i`` (:func:`ksbcore.measure_deconvolved` with
    ``noise_bias=True``)."""
    sums = fourier_sums(spectra, band, u, v, omega)
    sigma2 = np.broadcast_to(np.asarray(sigma2, float), np.shape(omega))
    if np.shape(inverse_power)[0] == 1:
        # one PSF: the covariance depends on omega alone, times sigma^2 (computed once per width)
        widths, which = np.unique(omega, return_inverse=True)
        unit = fourier_noise_covariance(inverse_power, widths, np.ones(widths.size), band)
        cov = unit[which.ravel()] * sigma2[:, None, None]
    else:
        cov = fourier_noise_covariance(inverse_power, omega, sigma2, band)
    return second_order_bias(sums, cov, omega)
