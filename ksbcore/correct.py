"""Galaxy moments corrected for camera distortion and PSF, every stage kept.

The chain (paper section "Overview of the Method") undoes, in reverse order,
what happened to the image: intrinsic -> lensing -> PSF -> camera -> observed.

``d`` -- camera distortion
    eq:jij_dcorrection with ``D(J')`` of eq:d_tensor at the galaxy's weight
    ``omega``; fourth order by eq:jijkl_dcorrection (``method="paper"``) or
    its weighted first-order form (``"improved"``, see
    :mod:`ksbcore.distortion`).
``a`` -- PSF anisotropy
    eq:jij_acorrection, ``J = J' - C(J') P^a`` with ``C`` of eq:c_tensor and
    ``P^a = P - g^2 I`` (eq:pij_decomp).  The residual is second order in
    ``P^a``: for Gaussian galaxies of size 1-3 px in a Gaussian PSF of
    ``g = 0.89`` px at ``omega = 2`` px, for galaxies of ``e = 0.3`` at
    ``|e^p| = 0.1`` it is at most 6e-4 px^2 on ``J`` and 1.1e-4 on ``e``
    (2.3e-3 px^2 and 4.8e-4 at ``|e^p| = 0.2``); the ``i`` stage amplifies
    it to 8e-4 px^2 and 3.4e-4 (3.3e-3 px^2 and 1.5e-3).  In a ring of
    orientations it is mostly radial and averages to a multiplicative bias of
    ~5e-4 at ``|e^p| = 0.1``
    (``tests/test_correct.py``).  ``"improved"`` also removes ``P^a`` from the
    fourth-order moments, to first order (below).
``i`` -- isotropic PSF
    eq:jij_icorrection, exact for the Gaussian ``p^i`` of eq:pi_Gaussian:
    ``J^{omega_g} = (g/g_omega)^4 (J' - g_omega^2 I)`` with ``omega_g`` and
    ``g_omega`` of eq:omega_g.  The moments are then weighted with
    ``omega_g``, and so are their spinors.

Fourth-order moments
    ``method="paper"``: eq:jijkl_correction (unweighted approximation) at the
    ``i`` stage, ``J_ijkl = J'_ijkl - P_ijkl - 6 P_[ij J'_kl] + 6 P_[ij P_kl]``
    with the moments ``J'`` entering the PSF correction, spinors normalised
    with ``omega_g``.  At WFPC2 sampling this biases ``lambda`` and so ``G``:
    a Gaussian galaxy of sigma 2.56 px in a round Gaussian PSF of g = 0.89 px
    at omega = 2 px recovers a shear of 0.0168 for an input 0.0300 (0.0171
    if the spinors are normalised with the observed ``d'^2`` rather than the
    corrected ``d^2``; here ``d^2`` is always that of the stage's own moments).

    ``method="improved"`` (default): the isotropic part removed exactly, as
    eq:jij_icorrection is derived.  The product of the weight and the
    convolution kernel is, completing the square,
    ``w_omega(theta) p^i(theta - theta') = N(theta; s theta', g_omega^2 I)
    w_{omega_g}(theta')`` with ``s = (g_omega/g)^2``, so the weighted moments of
    the convolved image are the moments of ``s theta' + z`` (``z`` Gaussian of
    variance ``g_omega^2``) averaged with the weight ``omega_g``:

    .. math::
        J'_{ijkl} = s^4 J_{ijkl} + 6 s^2 g_\\omega^2 \\delta_{[ij} J_{kl]}
                    + 3 g_\\omega^4 \\delta_{[ij} \\delta_{kl]},

    with unprimed moments weighted at ``omega_g``; with
    ``s^2 J_kl = J'_kl - g_omega^2 delta_kl`` it inverts to
    ``J_ijkl = s^-4 [J'_ijkl - 6 g_omega^2 delta_[ij J'_kl] + 3 g_omega^4 delta_[ij delta_kl]]``.
    The same case recovers 0.02999.  The anisotropic part enters the
    fourth-order moments too: a compact kernel of moments ``P^a`` changes the
    image by ``(1/2) P^a_mn d_m d_n i``; integrating by parts against
    ``theta^4 w`` gives, to first order,

    .. math::
        \\Delta J_{ijkl} = 6 P^a_{[ij} J_{kl]} - \\frac{4}{\\omega^2} P^a_{m[i} J_{jkl]m}
          + \\frac{1}{2\\omega^4} (P^a_{mn} J_{mnijkl} - J_{ijkl} P^a_{mn} J_{mn}),

    (``P^a`` is traceless), with the sixth moments closed by
    :func:`ksbcore.distortion.sixth_moment_contraction`; the ``a`` stage
    subtracts it.  This is exact to first order for a Gaussian galaxy.

Limits
    Both stages a and i take the PSF to be a Gaussian (``p = p^i * p^a``,
    eq:pi_Gaussian).  On Gaussian PSFs the improved chain is unbiased (tests
    here; ``validation/shear_recovery.py --control``, results in
    ``validation/results/shear_recovery_control.ecsv``).  On the WFPC2 optical
    PSF, whose weighted moments depend on the weight, it is not: small (1 < d'
    < 1.5 px) galaxies get a positive multiplicative shear bias of several
    percent, large ones a negative one (``validation/shear_recovery.py``,
    results in ``validation/results/shear_recovery.ecsv``).
    :mod:`ksbcore.deconvolve` measures the intrinsic ``omega_g``-weighted
    moments exactly for any PSF from an oversampled star image and replaces
    stages a and i (and d, given the camera's ``phi``).

Conventions: :mod:`ksbcore.conventions`; tensors: :mod:`ksbcore.tensors`.
"""

import numpy as np

from . import flags as fl
from . import arguments
from ._callable import make_callable
from .distortion import _inv_omega2, distortion_response, sixth_contraction_form
from .errors import DataError
from .tensors import (
    QUAD_SUFFIXES,
    QUARTIC_SUFFIXES,
    form_directional,
    form_product,
    from_form,
    quad_components,
    quad_dot,
    quad_from_components,
    quad_matrix_sym,
    quartic_components,
    quartic_contraction,
    quartic_from_components,
    table_components,
    components_columns,
    to_form,
)
from .shapes import component_shape_columns
from .vocabulary import MOMENT_METHODS

__all__ = [
    "correct",
    "correct_stages",
    "c_tensor",
    "anisotropic_correction",
    "isotropic_correction",
    "STAGE_COLUMNS",
]

_METHODS = MOMENT_METHODS
_MOMENT_COLUMNS = tuple("j" + s for s in QUAD_SUFFIXES + QUARTIC_SUFFIXES)
#: Columns each stage table recomputes (the rest is copied from the input).
STAGE_COLUMNS = (*_MOMENT_COLUMNS, "omega_g", "d2", "e1", "e2", "lam", "mu1", "mu2", "nu1", "nu2",
                 "psf_g", "psf_e1", "psf_e2", "flags")


def c_tensor(J, J4, omega):
    """Convolution susceptibility tensor ``C_ijkl`` (eq:c_tensor).

    .. math::
        C_{ijkl} = \\delta_{ik}\\delta_{jl} - \\frac{2}{\\omega^2} J_{k[i}\\delta_{j]l}
                 + \\frac{1}{2\\omega^4} (J_{ijkl} - J_{ij} J_{kl})

    so that ``J'_ij = J_ij + C_ijkl P_kl`` (eq:jij_convolved).

    Parameters
    ----------
    J, J4 : arrays ``(N, 2, 2)``, ``(N, 2, 2, 2, 2)``
        Weighted moments, pixels^2 and pixels^4.
    omega : float or (N,) array
        Weight width, pixels.

    Returns
    -------
    (N, 2, 2, 2, 2) array (dimensionless).
    """
    J = np.asarray(J, dtype=float)
    eye = np.eye(2)
    inv2 = _inv_omega2(omega, 4)
    delta = np.einsum("ik,jl->ijkl", eye, eye)
    J_sym = 0.5 * (np.einsum("...ki,jl->...ijkl", J, eye) + np.einsum("...kj,il->...ijkl", J, eye))
    JJ = np.einsum("...ij,...kl->...ijkl", J, J)
    return delta - 2 * inv2 * J_sym + 0.5 * inv2**2 * (np.asarray(J4, dtype=float) - JJ)


def anisotropic_correction(J, J4, Pa, omega, *, method="improved"):
    """Correct weighted moments for the anisotropic PSF part (stage ``a``).

    ``J_ij = J'_ij - C'_ijkl P^a_kl`` (eq:jij_acorrection, ``C' = C(J')``).
    Fourth order: unchanged for ``method="paper"`` (its PSF correction of
    ``J_ijkl`` is eq:jijkl_correction at the ``i`` stage); for
    ``"improved"`` the first-order response given in the module docstring is
    subtracted.  Full-tensor form of :func:`anisotropic_components`.

    Parameters
    ----------
    J, J4 : arrays
        Observed (distortion-corrected) moments at weight ``omega``.
    Pa : (N, 2, 2) array
        ``P^a = P - g^2 I`` (eq:pij_decomp), pixels^2.
    omega : float or (N,) array
        Weight width, pixels.

    Returns
    -------
    J, J4 : arrays, still weighted at ``omega``.
    """
    j2, j4 = anisotropic_components(quad_components(J), quartic_components(J4), Pa, omega, method=method)
    return quad_from_components(j2), quartic_from_components(j4)


def anisotropic_components(j2, j4, Pa, omega, *, method="improved"):
    """Stage ``a`` on ``(3, N)`` and ``(5, N)`` components (:mod:`ksbcore.tensors`).

    ``C_ijkl P_kl = P_ij - omega^-2 (J P + P J)_ij + omega^-4 (J_ijkl P_kl -
    J_ij J_kl P_kl) / 2`` (eq:c_tensor contracted).  The fourth-order response
    of the module docstring has the form ``6 P^a(u) J(u) - omega^-2 (P^a u) .
    grad J4(u) + omega^-4 (A : grad grad J6(u) / 30 - J4(u) P^a : J) / 2``.
    """
    Pa = np.asarray(Pa, dtype=float)
    inv2 = 1.0 / np.asarray(omega, dtype=float) ** 2
    Pa_J = quad_dot(j2, Pa)
    CP = (quad_components(Pa) - inv2 * quad_matrix_sym(j2, Pa)
          + 0.5 * inv2**2 * (quartic_contraction(j4, Pa) - j2 * Pa_J))
    j2_out = j2 - CP
    if method == "paper":
        return j2_out, j4.copy()
    j2_form, j4_form = to_form(j2), to_form(j4)
    dJ4 = (6 * form_product(to_form(quad_components(Pa)), j2_form)
           - inv2 * form_directional(Pa, j4_form)
           + 0.5 * inv2**2 * (sixth_contraction_form(Pa, j2_form, j4_form) - j4_form * Pa_J))
    return j2_out, j4 - from_form(dJ4)


#: The form of the unit tensor ``delta_ij``, ``u1^2 + u2^2``.
_DELTA_FORM = np.array([1.0, 0.0, 1.0])


def isotropic_correction(J, J4, g, omega, *, method="improved", P=None, P4=None, J_conv=None, J4_conv=None):
    """Correct weighted moments for the isotropic Gaussian PSF part (stage ``i``).

    ``J^{omega_g} = (g/g_omega)^4 (J' - g_omega^2 I)`` (eq:jij_icorrection),
    ``omega_g^2 = omega^2 + g^2``, ``g_omega^-2 = g^-2 + omega^-2``
    (eq:omega_g).  Fourth order: see the module docstring (``"improved"``:
    exact inversion; ``"paper"``: eq:jijkl_correction, which needs the full
    PSF moments ``P``, ``P4`` and the convolved moments ``J_conv``,
    ``J4_conv`` that entered the PSF correction).  Full-tensor form of
    :func:`isotropic_components`.

    Parameters
    ----------
    J, J4 : arrays
        Moments at weight ``omega`` after the anisotropic correction.
    g : float or (N,) array
        PSF radius of eq:pij_decomp, pixels.
    omega : float or (N,) array
        Weight width of ``J``, pixels.

    Returns
    -------
    J, J4 : arrays, weighted at ``omega_g``.
    omega_g : ndarray, pixels.
    """
    if method not in _METHODS:
        msg = f"method must be one of {_METHODS}, got {method!r}"
        raise DataError(msg)
    paper = method == "paper"
    j2, j4, omega_g = isotropic_components(
        quad_components(J), quartic_components(J4), g, omega, method=method,
        p2=quad_components(P) if paper else None, p4=quartic_components(P4) if paper else None,
        j2_conv=quad_components(J_conv) if paper else None, j4_conv=quartic_components(J4_conv) if paper else None)
    return quad_from_components(j2), quartic_from_components(j4), omega_g


def isotropic_components(j2, j4, g, omega, *, method="improved", p2=None, p4=None, j2_conv=None, j4_conv=None):
    """Stage ``i`` on ``(3, N)`` and ``(5, N)`` components (:mod:`ksbcore.tensors`).

    Improved: ``J4 = s^-4 [J'4(u) - 6 g_omega^2 delta(u) J'(u) + 3 g_omega^4
    delta(u)^2]`` in forms; paper (eq:jijkl_correction): ``J'4 - P4 - 6 P(u)
    J'(u) + 6 P(u)^2`` with the convolved ``j2_conv, j4_conv`` and the PSF
    moments ``p2, p4``.  Returns ``(j2, j4, omega_g)``.
    """
    g2 = np.asarray(g, dtype=float) ** 2
    omega2 = np.asarray(omega, dtype=float) ** 2
    omega_g = np.sqrt(omega2 + g2)
    with np.errstate(divide="ignore", invalid="ignore"):
        g_w2 = np.where(g2 > 0, 1.0 / (1.0 / np.where(g2 > 0, g2, 1.0) + 1.0 / omega2), 0.0)
        s = np.where(g2 > 0, g_w2 / np.where(g2 > 0, g2, 1.0), 1.0)  # (g_omega / g)^2
    j2_out = j2 - g_w2 * _DELTA_FORM.reshape((3,) + (1,) * (j2.ndim - 1))
    j2_out /= s**2
    if method == "improved":
        delta = _DELTA_FORM.reshape((3,) + (1,) * (j2.ndim - 1))
        form = (to_form(j4) - 6 * g_w2 * form_product(delta, to_form(j2))
                + 3 * g_w2**2 * form_product(delta, delta))
        j4_out = from_form(form) / s**4
    elif method == "paper":
        p2_form = to_form(p2)
        form = (to_form(j4_conv) - to_form(p4) - 6 * form_product(p2_form, to_form(j2_conv))
                + 6 * form_product(p2_form, p2_form))
        j4_out = from_form(form)
    else:
        msg = f"method must be one of {_METHODS}, got {method!r}"
        raise DataError(msg)
    return j2_out, j4_out, omega_g


def _parse_stages(stages):
    stages = "" if stages is None else str(stages)
    if any(c not in "dai" for c in stages) or list(stages) != sorted(set(stages), key="dai".index):
        msg = f"stages must be an ordered subset of 'dai' (e.g. 'dai', 'da', 'ai'), got {stages!r}"
        raise DataError(msg)
    return stages


def _validate(galaxies, psf, phi, stages, method):
    if method not in _METHODS:
        msg = f"method must be one of {_METHODS}, got {method!r}"
        raise DataError(msg)
    missing = [c for c in (*_MOMENT_COLUMNS, "omega", "flags") if c not in galaxies.colnames]
    if missing:
        msg = f"galaxy table lacks column(s) {', '.join(missing)}"
        raise DataError(msg)
    n = len(galaxies)
    if ("a" in stages or "i" in stages):
        if psf is None:
            msg = f"stages {stages!r} need a psf table (one row per galaxy)"
            raise DataError(msg)
        need = ["p11", "p12", "p22", "flags"] + (["p" + s for s in QUARTIC_SUFFIXES] if method == "paper" else [])
        missing = [c for c in need if c not in psf.colnames]
        if missing:
            msg = f"psf table lacks column(s) {', '.join(missing)}"
            raise DataError(msg)
        if len(psf) != n:
            msg = f"psf table has {len(psf)} rows for {n} galaxies (one PSF row per galaxy is needed)"
            raise DataError(msg)
    if phi is not None:
        phi = arguments.numbers(phi, "phi", unit=None, ndim=3)
        if phi.shape not in ((2, 2), (n, 2, 2)):
            msg = f"phi must have shape (2, 2) or ({n}, 2, 2), got {phi.shape}"
            raise DataError(msg)
    return phi


def correct_stages(galaxies, psf=None, *, phi=None, stages="dai", method="improved"):
    """Every correction stage of the galaxy moments, each as a table.

    Parameters
    ----------
    galaxies : astropy.table.Table
        A ``measure_moments`` table: ``j11 ... j2222`` (pixels^2, pixels^4),
        ``omega`` (pixels), ``flags``; other columns are copied.
    psf : astropy.table.Table, optional
        A :func:`ksbcore.psf.psf_moments` table (camera-corrected), one row
        per galaxy: the PSF at that galaxy.  ``p11, p12, p22, flags``
        (and ``p1111 ... p2222`` for ``method="paper"``).  Needed by the
        ``a`` and ``i`` stages.
    phi : (N, 2, 2) or (2, 2) array, optional
        Camera distortion matrix (eq:phi_def) at each galaxy; ``None`` means no
        distortion (the ``d`` stage is then the identity).
    stages : str
        Ordered subset of ``"dai"``: which corrections to apply.
    method : {"improved", "paper"}
        Fourth-order treatment (module docstring).

    Returns
    -------
    dict
        Stage name -> Table, in order: ``"raw"`` then the cumulative stages
        (``"d"``, ``"da"``, ``"dai"`` for the default).  Each table has the
        input columns with ``j11 ... j2222``, ``d2, e1, e2, lam, mu1, mu2,
        nu1, nu2`` recomputed for that stage, ``omega_g`` (the weight width of
        the stage's moments: ``omega`` before ``i``, ``omega_g`` of
        eq:omega_g after; spinors are normalised with it), ``psf_g, psf_e1,
        psf_e2`` (the PSF used; NaN before ``a``/``i``), ``e1_err, e2_err``
        scaled by the ``i`` stage when present, and ``flags``: the input
        flags, ``PSF_INVALID`` from the first PSF stage where the PSF row is
        flagged or not finite, ``CORRECTION_FAILED`` where a stage gives a
        non-positive-definite quadrupole or a non-finite value.  Rows that
        fail hold NaN from that stage on.  Input order is kept.
    """
    stages = _parse_stages(stages)
    galaxies, psf = arguments.table(galaxies, "galaxies"), arguments.table(psf, "psf", optional=True)
    phi = _validate(galaxies, psf, phi, stages, method)
    columns = _stage_columns(galaxies, psf, phi, stages, method)
    return {name: _stage_table(galaxies, cols) for name, cols in columns.items()}


def _stage_table(galaxies, cols):
    """A copy of ``galaxies`` with a stage's columns set (added after the
    input's own columns, in :data:`STAGE_COLUMNS` order)."""
    out = galaxies.copy(copy_data=True)
    for col, values in cols.items():
        out[col] = values
    return out


def _usable(j2, j4):
    """Finite, positive-definite quadrupole and finite fourth-order moments."""
    with np.errstate(invalid="ignore"):
        det = j2[0] * j2[2] - j2[1] * j2[1]
        return np.isfinite(det) & (j2[0] > 0) & (det > 0) & np.isfinite(j4).all(axis=0)


def _stage_columns(galaxies, psf, phi, stages, method):
    """Each stage's recomputed columns (:data:`STAGE_COLUMNS` and the scaled
    ``e1_err, e2_err``), as arrays, in stage order; see :func:`correct_stages`.

    The chain runs on ``(3, N)`` and ``(5, N)`` components (closed forms of
    :mod:`ksbcore.tensors`); no table is touched until the caller builds one.
    """
    n = len(galaxies)
    J, J4 = table_components(galaxies)
    omega = np.asarray(galaxies["omega"], dtype=float)
    flags = np.asarray(galaxies["flags"], dtype=np.int64).copy()
    nan = np.full(n, np.nan)
    psf_info = (nan, nan, nan)
    if psf is not None and ("a" in stages or "i" in stages):
        P = np.stack([np.asarray(psf["p" + s], dtype=float) for s in QUAD_SUFFIXES])
        P4 = table_components(psf, "p")[1] if method == "paper" else None
        g2 = 0.5 * (P[0] + P[2])
        with np.errstate(invalid="ignore"):
            det = P[0] * P[2] - P[1] * P[1]
            psf_ok = (np.asarray(psf["flags"], dtype=np.int64) == 0) & np.isfinite(det) & (P[0] > 0) & (det > 0)
        if P4 is not None:
            psf_ok &= np.isfinite(P4).all(axis=0)
        with np.errstate(invalid="ignore"):
            g = np.sqrt(np.where(psf_ok, g2, np.nan))
        Pa = quad_from_components(P - g2 * np.array([1.0, 0.0, 1.0])[:, None])
        psf_info = (g, (P[0] - P[2]) / (2 * g2), P[1] / g2)
    e_err = None
    if "e1_err" in galaxies.colnames and "e2_err" in galaxies.colnames:
        e_err = (np.asarray(galaxies["e1_err"], float), np.asarray(galaxies["e2_err"], float))

    def columns(J, J4, w, flags, info, e_err):
        cols = {**components_columns(J, J4, "j"), "omega_g": w, **component_shape_columns(J, J4, w),
                "psf_g": info[0], "psf_e1": info[1], "psf_e2": info[2]}
        cols = {k: np.asarray(v, dtype=float) for k, v in cols.items()}
        if e_err is not None:
            cols["e1_err"], cols["e2_err"] = e_err
        cols["flags"] = flags.copy()
        return cols

    result = {"raw": columns(J, J4, omega, flags, (nan, nan, nan), e_err)}
    # Rows still carried through the chain; a row that a stage breaks gets
    # CORRECTION_FAILED once, and NaN from there on.
    alive = _usable(J, J4) & ((flags & fl.BAD_MOMENTS) == 0)
    name = ""
    w = omega
    info = (nan, nan, nan)
    psf_used = False
    J_conv, J4_conv = J, J4
    for stage in stages:
        name += stage
        if stage == "d":
            if phi is not None:
                dJ, dJ4 = distortion_response(J, J4, phi, omega, method)
                J, J4 = J - dJ, J4 - dJ4
            J_conv, J4_conv = J, J4
        else:
            if not psf_used:
                flags = flags | np.where(psf_ok, 0, fl.PSF_INVALID)
                alive &= psf_ok
                info = psf_info
                psf_used = True
            if stage == "a":
                J, J4 = anisotropic_components(J, J4, Pa, omega, method=method)
            else:
                trace_in = J[0] + J[2]
                J, J4, w = isotropic_components(J, J4, g, omega, method=method, p2=P, p4=P4,
                                                j2_conv=J_conv, j4_conv=J4_conv)
                if e_err is not None:
                    # e = (J11 - J22, 2 J12) / trace, and the i stage lowers the trace by 2 g_omega^2
                    with np.errstate(invalid="ignore", divide="ignore"):
                        factor = np.abs(trace_in / (trace_in - 2 * g**2 * omega**2 / (g**2 + omega**2)))
                    e_err = (e_err[0] * factor, e_err[1] * factor)
        ok = _usable(J, J4) & (w > 0)  # omega = inf (unweighted moments) is allowed
        flags = flags | np.where(alive & ~ok, fl.CORRECTION_FAILED, 0)
        alive &= ok
        J = np.where(alive, J, np.nan)
        J4 = np.where(alive, J4, np.nan)
        result[name] = columns(J, J4, w, flags, info, e_err)
    return result


def correct(galaxies, psf=None, *, phi=None, stages="dai", method="improved"):
    """Galaxy moments corrected for camera distortion and PSF (the last stage).

    A thin wrapper of :func:`correct_stages` returning only the last stage;
    see there for the parameters and columns (at least ``j11 ... j2222,
    omega_g, d2, e1, e2, lam, mu1, mu2, nu1, nu2, flags``).
    """
    stages = _parse_stages(stages)
    galaxies, psf = arguments.table(galaxies, "galaxies"), arguments.table(psf, "psf", optional=True)
    phi = _validate(galaxies, psf, phi, stages, method)
    columns = _stage_columns(galaxies, psf, phi, stages, method)
    return _stage_table(galaxies, list(columns.values())[-1])


# ksbcore.correct is this module, and calling it calls correct() (ksbcore._callable)
make_callable(__name__)
