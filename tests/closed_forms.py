"""Closed-form moments of elliptical Gaussians, for the correction-chain tests.

An elliptical Gaussian of covariance ``Sigma`` (pixels^2) measured with the
normalised circular Gaussian weight of width ``omega`` (eq:w_Gaussian) about
its centre has the moments of a Gaussian of covariance
``S = (Sigma^-1 + omega^-2 I)^-1``: ``J = S`` and
``J_ijkl = S_ij S_kl + S_ik S_jl + S_il S_jk``.  A Gaussian PSF of covariance
``P`` maps ``Sigma -> Sigma + P``; a distortion ``A = I + phi`` maps
``Sigma -> A Sigma A^T``; a shear ``gamma`` (reduced shear, ``kappa = 0``) maps
``Sigma -> L Sigma L^T`` with ``L = [[1 + g1, g2], [g2, 1 - g1]]``.
These are exact statements, independent of the code under test.
"""

import numpy as np
from astropy.table import Table

from ksbcore.tensors import quad_columns, quartic_columns


def weighted(Sigma, omega):
    """``S = (Sigma^-1 + omega^-2 I)^-1``; ``omega = inf`` returns Sigma."""
    Sigma = np.asarray(Sigma, dtype=float)
    inv = 1.0 / np.asarray(omega, dtype=float) ** 2
    inv = inv.reshape(inv.shape + (1, 1))
    return np.linalg.inv(np.linalg.inv(Sigma) + inv * np.eye(2))


def gauss_j4(S):
    """Fourth moments of a centred Gaussian of covariance ``S``: 3 pairings."""
    return (np.einsum("...ij,...kl->...ijkl", S, S) + np.einsum("...ik,...jl->...ijkl", S, S)
            + np.einsum("...il,...jk->...ijkl", S, S))


def moments(Sigma, omega):
    """``(J, J4)`` of a Gaussian ``Sigma`` with weight ``omega``."""
    S = weighted(Sigma, omega)
    return S, gauss_j4(S)


def covariance(sigma, e=0.0, angle=0.0):
    """Covariance of size ``sigma`` (``det^(1/4)``, pixels), axis ratio from
    ``|e| = (a^2 - b^2)/(a^2 + b^2)``, major axis at ``angle`` (radians)."""
    sigma, e, angle = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (sigma, e, angle)))
    ratio2 = (1 - e) / (1 + e)  # b^2 / a^2
    a2 = sigma**2 / np.sqrt(ratio2)
    b2 = sigma**2 * np.sqrt(ratio2)
    c, s = np.cos(angle), np.sin(angle)
    R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    D = np.zeros(sigma.shape + (2, 2))
    D[..., 0, 0] = a2
    D[..., 1, 1] = b2
    return R @ D @ np.swapaxes(R, -1, -2)


def shear_matrix(gamma1, gamma2):
    """``L = [[1 + g1, g2], [g2, 1 - g1]]`` (kappa = 0 lensing Jacobian inverse)."""
    g1, g2 = np.broadcast_arrays(np.asarray(gamma1, float), np.asarray(gamma2, float))
    return np.stack([np.stack([1 + g1, g2], -1), np.stack([g2, 1 - g1], -1)], -2)


def transform(Sigma, A):
    """``A Sigma A^T``."""
    return A @ Sigma @ np.swapaxes(A, -1, -2)


def moments_table(J, J4, omega, **extra):
    """A ``measure_moments``-like table of the given moments (flags 0)."""
    J = np.asarray(J, dtype=float)
    n = J.shape[0]
    cols = {**quad_columns(J, "j"), **quartic_columns(J4, "j")}
    cols["omega"] = np.broadcast_to(np.asarray(omega, dtype=float), (n,)).copy()
    cols["flags"] = np.zeros(n, dtype=np.int64)
    cols.update(extra)
    return Table(cols)


def psf_table(P, P4=None, flags=None):
    """A ``psf_moments``-like table from unweighted PSF moments ``P``."""
    P = np.asarray(P, dtype=float)
    if P4 is None:
        P4 = gauss_j4(P)
    n = P.shape[0]
    cols = {**quad_columns(P, "p"), **quartic_columns(P4, "p")}
    g2 = 0.5 * (P[:, 0, 0] + P[:, 1, 1])
    cols["g"] = np.sqrt(g2)
    cols["e1"] = (P[:, 0, 0] - P[:, 1, 1]) / (2 * g2)
    cols["e2"] = P[:, 0, 1] / g2
    cols["flags"] = np.zeros(n, dtype=np.int64) if flags is None else np.asarray(flags)
    return Table(cols)
