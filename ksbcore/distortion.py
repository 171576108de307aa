"""Distortions of Gaussian-weighted moments and their correction (paper section "Distortion").

A distortion maps the true position ``x`` to the observed ``x' = x + dx(x)``
(eq:deltax) with the distortion matrix ``phi_ij = d(dx_i)/dx_j`` (eq:phi_def),

.. math::
    \\phi = \\begin{pmatrix} \\kappa + \\gamma_1 & \\gamma_2 + \\rho \\\\
                             \\gamma_2 - \\rho & \\kappa - \\gamma_1 \\end{pmatrix}.

Locally the image is mapped by ``A = I + phi``: an elliptical Gaussian of
covariance ``Sigma`` becomes one of covariance ``A Sigma A^T``.  Every function
here is first order in ``phi`` (as the paper), batched over objects: ``J`` is
``(N, 2, 2)`` (pixels^2), ``J4`` ``(N, 2, 2, 2, 2)`` (pixels^4), ``phi``
``(N, 2, 2)`` or ``(2, 2)`` (dimensionless), ``omega`` a scalar or ``(N,)``
(pixels; ``numpy.inf`` for unweighted moments).  Index 0 is x, 1 is y
(:mod:`ksbcore.conventions`).

Fourth-order moments
    The paper corrects ``J_ijkl`` in the unweighted approximation
    (eq:jijkl_dcorrection).  The exact first-order weighted form needs the
    sixth-order moments; :func:`sixth_moment_contraction` closes them with the
    cumulant closure (sixth and odd cumulants zero), exact for a Gaussian, which
    gives the weighted correction used by ``method="improved"``.
"""

import numpy as np

from .tensors import (
    form_directional,
    form_hessian_contraction,
    form_product,
    from_form,
    quad_components,
    quad_dot,
    quad_from_components,
    quad_matrix_sym,
    quartic_components,
    quartic_contraction,
    quartic_from_components,
    to_form,
)

__all__ = [
    "phi_matrix",
    "phi_components",
    "d_tensor",
    "distort_moments",
    "undistort_moments",
    "sixth_moment_contraction",
    "sixth_contraction_form",
    "distortion_response",
]


def _inv_omega2(omega, rank):
    """``omega^-2`` shaped to broadcast against batched tensors of ``rank``.

    ``omega = inf`` gives 0 (unweighted moments).
    """
    inv = 1.0 / np.asarray(omega, dtype=float) ** 2
    return inv.reshape(inv.shape + (1,) * rank)


def phi_matrix(kappa=0.0, gamma1=0.0, gamma2=0.0, rho=0.0):
    """Distortion matrix of eq:phi_def from its parameters.

    Parameters
    ----------
    kappa, gamma1, gamma2, rho : float or array_like
        Convergence, shear components and rotation (dimensionless); they
        broadcast against each other.

    Returns
    -------
    phi : ndarray, shape ``(..., 2, 2)``
        ``[[kappa + gamma1, gamma2 + rho], [gamma2 - rho, kappa - gamma1]]``.
    """
    k, g1, g2, r = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (kappa, gamma1, gamma2, rho)))
    return np.stack([np.stack([k + g1, g2 + r], -1), np.stack([g2 - r, k - g1], -1)], -2)


def phi_components(phi):
    """Inverse of :func:`phi_matrix`: dict of ``kappa, gamma1, gamma2, rho``."""
    phi = np.asarray(phi, dtype=float)
    p11, p12, p21, p22 = phi[..., 0, 0], phi[..., 0, 1], phi[..., 1, 0], phi[..., 1, 1]
    return {
        "kappa": 0.5 * (p11 + p22),
        "gamma1": 0.5 * (p11 - p22),
        "gamma2": 0.5 * (p12 + p21),
        "rho": 0.5 * (p12 - p21),
    }


def sixth_moment_contraction(A, J, J4):
    """``A_mn J_mnijkl`` with the sixth moments closed on ``J`` and ``J4``.

    The closure sets the sixth and all odd cumulants to zero:
    ``J_ijklmn ~ 15 J_(ijkl J_mn) - 30 J_(ij J_kl J_mn)`` (fully symmetrised,
    15 distinct terms each), exact for an elliptical Gaussian, whose moments
    are ``J_ijkl = 3 J_(ij J_kl)`` and ``J_ijklmn = 15 J_(ij J_kl J_mn)``.
    Computed in closed form over the components (:func:`sixth_contraction_form`).

    Parameters
    ----------
    A : (N, 2, 2) or (2, 2) array
        Tensor contracted on two indices (the symmetric part is used).
    J, J4 : arrays
        Quadrupole (pixels^2) and fully symmetric fourth-order (pixels^4) moments.

    Returns
    -------
    (N, 2, 2, 2, 2) array, pixels^6 times the units of ``A``.
    """
    form = sixth_contraction_form(A, to_form(quad_components(J)), to_form(quartic_components(J4)))
    return quartic_from_components(from_form(form))


def sixth_contraction_form(A, j2_form, j4_form):
    """The binary form (:mod:`ksbcore.tensors`) of :func:`sixth_moment_contraction`.

    The closure's rank-6 form is ``15 J4(u) J2(u) - 30 J2(u)^3`` and contracting
    two indices with ``A`` is ``A : grad grad / 30`` of it.
    """
    six = 0.5 * form_product(j4_form, j2_form) - form_product(form_product(j2_form, j2_form), j2_form)
    return form_hessian_contraction(A, six)


def d_tensor(J, J4, omega):
    """Distortion susceptibility tensor ``D_ijkl`` (eq:d_tensor).

    .. math::
        D_{ijkl} = 2 \\delta_{k[i} J_{j]l} + \\omega^{-2} (J_{ij} J_{kl} - J_{ijkl})

    (the bracket symmetrises over ``i, j`` only), so that
    ``J'_ij = J_ij + D_ijkl phi_kl + O(phi^2)`` (eq:jij_distorted).

    Parameters
    ----------
    J, J4 : arrays
        Weighted moments, pixels^2 and pixels^4.
    omega : float or (N,) array
        Their weight width, pixels; ``inf`` for unweighted moments.

    Returns
    -------
    (N, 2, 2, 2, 2) array, pixels^2.
    """
    J = np.asarray(J, dtype=float)
    J4 = np.asarray(J4, dtype=float)
    eye = np.eye(2)
    first = np.einsum("ki,...jl->...ijkl", eye, J) + np.einsum("kj,...il->...ijkl", eye, J)
    return first + _inv_omega2(omega, 4) * (np.einsum("...ij,...kl->...ijkl", J, J) - J4)


def distortion_response(j2, j4, phi, omega, method):
    """First-order changes ``(dJ, dJ4)`` of the moments under ``phi``, as
    ``(3, N)`` and ``(5, N)`` components (:mod:`ksbcore.tensors`).

    ``dJ = D_ijkl phi_kl = phi J + J phi^T + omega^-2 (J (J : phi) - J4 : phi)``
    (eq:d_tensor); ``dJ4 = 4 phi_m[l J_ijk]m`` (eq:jijkl_dcorrection), whose
    form is ``(phi^T u) . grad J4(u)``, plus for ``method="improved"`` the
    weight term ``omega^-2 (J_ijkl J_mn - J_ijklmn) phi_mn``.
    """
    if method not in ("paper", "improved"):
        msg = f"method must be 'paper' or 'improved', got {method!r}"
        raise ValueError(msg)
    phi = np.asarray(phi, dtype=float)
    inv2 = 1.0 / np.asarray(omega, dtype=float) ** 2
    phi_J = quad_dot(j2, phi)
    dJ = quad_matrix_sym(j2, np.swapaxes(phi, -1, -2)) + inv2 * (j2 * phi_J - quartic_contraction(j4, phi))
    j4_form = to_form(j4)
    dJ4 = form_directional(np.swapaxes(phi, -1, -2), j4_form)
    if method == "improved":
        dJ4 = dJ4 + inv2 * (j4_form * phi_J - sixth_contraction_form(phi, to_form(j2), j4_form))
    return dJ, from_form(dJ4)


def _tensor_response(J, J4, phi, omega, method):
    """:func:`distortion_response` for full tensors."""
    dJ, dJ4 = distortion_response(quad_components(J), quartic_components(J4), phi, omega, method)
    return quad_from_components(dJ), quartic_from_components(dJ4)


def distort_moments(J, J4, phi, omega, *, method="improved"):
    """Moments of a distorted image, to first order in ``phi`` (forward model).

    ``J'_ij = J_ij + D_ijkl(J) phi_kl`` (eq:jij_distorted) and
    ``J'_ijkl = J_ijkl + 4 J_m[ijk phi_l]m`` plus, for
    ``method="improved"``, the weight term
    ``omega^-2 (J_ijkl J_mn - J_ijklmn) phi_mn`` with the sixth moments from
    :func:`sixth_moment_contraction`.  ``method="paper"`` keeps the unweighted
    fourth-order form (the inverse of eq:jijkl_dcorrection).

    Returns
    -------
    J_obs, J4_obs : arrays, pixels^2 and pixels^4.
    """
    J = np.asarray(J, dtype=float)
    J4 = np.asarray(J4, dtype=float)
    dJ, dJ4 = _tensor_response(J, J4, phi, omega, method)
    return J + dJ, J4 + dJ4


def undistort_moments(J_obs, J4_obs, phi, omega, *, method="improved"):
    """Correct moments for a known distortion, to first order in ``phi``.

    .. math::
        J_{ij} = J'_{ij} - D'_{ijkl} \\phi_{kl}, \\qquad
        J_{ijkl} = J'_{ijkl} - 4 J'_{m[ijk} \\phi_{l]m}

    (eq:jij_dcorrection with ``D' = D(J')`` of eq:d_tensor, and
    eq:jijkl_dcorrection).  With ``method="improved"`` the fourth-order
    correction also carries the weight term
    ``- omega^-2 (J'_ijkl J'_mn - J'_ijklmn) phi_mn`` (sixth moments closed by
    :func:`sixth_moment_contraction`); it vanishes for ``omega = inf``, where
    both methods are the paper's.  The residual is ``O(phi^2)``.

    Parameters
    ----------
    J_obs, J4_obs : arrays
        Observed (distorted) moments, pixels^2 and pixels^4.
    phi : (N, 2, 2) or (2, 2) array
        Distortion matrix (eq:phi_def) at the object.
    omega : float or (N,) array
        Weight width of the moments, pixels; ``inf`` for unweighted moments
        (e.g. PSF moments).
    method : {"improved", "paper"}

    Returns
    -------
    J, J4 : arrays, the undistorted moments with the same weight width.
    """
    J_obs = np.asarray(J_obs, dtype=float)
    J4_obs = np.asarray(J4_obs, dtype=float)
    dJ, dJ4 = _tensor_response(J_obs, J4_obs, phi, omega, method)
    return J_obs - dJ, J4_obs - dJ4
