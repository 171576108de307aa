"""Moment tensors: packing to and from table columns, the symmetriser, and
closed forms over the independent components.

The public correction functions take full tensors, shape ``(N, 2, 2)`` for
``J_ij`` and ``(N, 2, 2, 2, 2)`` for ``J_ijkl`` (index 0 = x, 1 = y, see
:mod:`ksbcore.conventions`), in which the paper's index expressions are
``numpy.einsum`` calls and :func:`symmetrize` is eq:symmetrizer.  Tables hold
only the independent components, and so does the hot path
(:func:`ksbcore.correct.correct_stages`): its kernels work on the 3 + 5
components through the binary-form identities at the end of this module,
which give the symmetrised products without building any rank-4 tensor or
summing 24 permutations.
"""

import itertools
import math

import numpy as np

QUAD_SUFFIXES = ("11", "12", "22")
QUARTIC_SUFFIXES = ("1111", "1112", "1122", "1222", "2222")


def _indices(suffix):
    return tuple(int(c) - 1 for c in suffix)


def quad_tensor(table, prefix="j"):
    """``(N, 2, 2)`` symmetric tensor from columns ``{prefix}11, 12, 22``."""
    a, b, c = (np.asarray(table[prefix + s], dtype=float) for s in QUAD_SUFFIXES)
    return np.stack([np.stack([a, b], -1), np.stack([b, c], -1)], -2)


def quartic_tensor(table, prefix="j"):
    """``(N, 2, 2, 2, 2)`` fully symmetric tensor from ``{prefix}1111 ... 2222``."""
    comps = {s: np.asarray(table[prefix + s], dtype=float) for s in QUARTIC_SUFFIXES}
    n = next(iter(comps.values())).shape
    out = np.empty(n + (2, 2, 2, 2))
    for idx in itertools.product(range(2), repeat=4):
        ones = 4 - sum(idx)  # how many indices are x
        suffix = "1" * ones + "2" * (4 - ones)
        out[(...,) + idx] = comps[suffix]
    return out


def quad_columns(tensor, prefix="j"):
    """Dict of the independent components of ``(N, 2, 2)`` tensors."""
    tensor = np.asarray(tensor)
    return {prefix + s: tensor[(...,) + _indices(s)] for s in QUAD_SUFFIXES}


def quartic_columns(tensor, prefix="j"):
    """Dict of the independent components of ``(N, 2, 2, 2, 2)`` tensors."""
    tensor = np.asarray(tensor)
    return {prefix + s: tensor[(...,) + _indices(s)] for s in QUARTIC_SUFFIXES}


def symmetrize(tensor, rank):
    """Symmetrise ``tensor`` over its last ``rank`` axes (eq:symmetrizer).

    ``A_[i1...in] = (1/n!) (A_i1...in + all n! permutations)``; leading axes
    are batch axes.
    """
    tensor = np.asarray(tensor, dtype=float)
    batch = tensor.ndim - rank
    total = np.zeros_like(tensor)
    for perm in itertools.permutations(range(rank)):
        total += np.transpose(tensor, tuple(range(batch)) + tuple(batch + p for p in perm))
    return total / math.factorial(rank)


def sym_outer(a, b):
    """The symmetrised outer product ``a_[ij b_kl]`` of batched rank-2 tensors."""
    return symmetrize(np.einsum("...ij,...kl->...ijkl", a, b), 4)


# --------------------------------------------------------------------------
# Closed forms over the independent components (the hot path)
# --------------------------------------------------------------------------
#
# A symmetric rank-n tensor in 2-D has n + 1 independent components ``t_k``
# (``k`` indices equal to 2, i.e. y): ``(J11, J12, J22)`` and ``(J1111, J1112,
# J1122, J1222, J2222)``.  It is the same thing as the binary form
# ``T(u) = T_{i1..in} u_i1 .. u_in = sum_k C(n, k) t_k u1^(n-k) u2^k``, and the
# symmetriser (eq:symmetrizer) becomes algebra on forms: the form of
# ``a_[ij b_kl]`` is ``a(u) b(u)``; the form of ``A_m[i T_jkl]m`` (A symmetric)
# is ``(A u) . grad T(u) / 4``; the form of ``A_mn T_mnijkl`` (rank 6 -> 4) is
# ``A : grad grad T(u) / 30``.  Component arrays here have the component axis
# first (``(3, N)``, ``(5, N)``) so that every component is contiguous; every
# operation is a few dozen vectorised multiply-adds over the N objects.

_BINOMIALS = {n: np.array([math.comb(n, k) for k in range(n + 1)], dtype=float) for n in range(7)}


def quad_components(tensor):
    """``(3, ...)`` components ``(T11, T12, T22)`` of ``(..., 2, 2)`` tensors."""
    tensor = np.asarray(tensor, dtype=float)
    return np.stack([tensor[..., 0, 0], tensor[..., 0, 1], tensor[..., 1, 1]])


def quartic_components(tensor):
    """``(5, ...)`` components ``(T1111, T1112, T1122, T1222, T2222)`` of
    ``(..., 2, 2, 2, 2)`` fully symmetric tensors."""
    tensor = np.asarray(tensor, dtype=float)
    return np.stack([tensor[(...,) + _indices(s)] for s in QUARTIC_SUFFIXES])


def quad_from_components(c):
    """``(..., 2, 2)`` tensors from ``(3, ...)`` components."""
    c = np.asarray(c, dtype=float)
    return np.stack([np.stack([c[0], c[1]], -1), np.stack([c[1], c[2]], -1)], -2)


def quartic_from_components(c):
    """``(..., 2, 2, 2, 2)`` fully symmetric tensors from ``(5, ...)`` components."""
    c = np.asarray(c, dtype=float)
    out = np.empty(c.shape[1:] + (2, 2, 2, 2))
    for idx in itertools.product(range(2), repeat=4):
        out[(...,) + idx] = c[sum(idx)]
    return out


def table_components(table, prefix="j"):
    """``(3, N)`` and ``(5, N)`` components from the columns ``{prefix}11 ... {prefix}2222``."""
    quad = np.stack([np.asarray(table[prefix + s], dtype=float) for s in QUAD_SUFFIXES])
    quartic = np.stack([np.asarray(table[prefix + s], dtype=float) for s in QUARTIC_SUFFIXES])
    return quad, quartic


def components_columns(quad, quartic, prefix="j"):
    """Dict of the columns ``{prefix}11 ... {prefix}2222`` from components."""
    return {**{prefix + s: quad[k] for k, s in enumerate(QUAD_SUFFIXES)},
            **{prefix + s: quartic[k] for k, s in enumerate(QUARTIC_SUFFIXES)}}


def to_form(c):
    """Coefficients of the binary form ``u1^(n-k) u2^k`` from components."""
    c = np.asarray(c, dtype=float)
    return c * _BINOMIALS[c.shape[0] - 1].reshape((-1,) + (1,) * (c.ndim - 1))


def from_form(f):
    """Components from the coefficients of a binary form (inverse of :func:`to_form`)."""
    return f / _BINOMIALS[f.shape[0] - 1].reshape((-1,) + (1,) * (f.ndim - 1))


def form_product(a, b):
    """Coefficients of the product of two binary forms (axis 0: coefficients)."""
    shape = np.broadcast_shapes(a.shape[1:], b.shape[1:])
    out = np.zeros((a.shape[0] + b.shape[0] - 1,) + shape)
    for i in range(a.shape[0]):
        for j in range(b.shape[0]):
            out[i + j] += a[i] * b[j]
    return out


def form_gradient(f):
    """``(d f / d u1, d f / d u2)``, each a form one degree lower."""
    n = f.shape[0] - 1
    k = np.arange(n, dtype=float).reshape((-1,) + (1,) * (f.ndim - 1))
    return (n - k) * f[:-1], (k + 1) * f[1:]


def linear_forms(A):
    """The two linear forms ``(A u)_1, (A u)_2`` of ``(..., 2, 2)`` matrices, as
    coefficient arrays ``(2, ...)``."""
    A = np.asarray(A, dtype=float)
    return np.stack([A[..., 0, 0], A[..., 0, 1]]), np.stack([A[..., 1, 0], A[..., 1, 1]])


def form_directional(A, f):
    """``(A u) . grad f(u)`` for ``(..., 2, 2)`` matrices ``A`` (same degree as ``f``)."""
    r1, r2 = linear_forms(A)
    d1, d2 = form_gradient(f)
    return form_product(r1, d1) + form_product(r2, d2)


def form_hessian_contraction(A, f):
    """``A_mn d^2 f / du_m du_n`` (only the symmetric part of ``A`` enters)."""
    A = np.asarray(A, dtype=float)
    d1, d2 = form_gradient(f)
    d11, d12 = form_gradient(d1)
    _, d22 = form_gradient(d2)
    return A[..., 0, 0] * d11 + (A[..., 0, 1] + A[..., 1, 0]) * d12 + A[..., 1, 1] * d22


def quartic_contraction(q, A):
    """``T_ijkl A_kl`` of fully symmetric quartic components ``q`` (5, ...) with
    ``(..., 2, 2)`` matrices: ``(3, ...)`` components of a symmetric matrix."""
    A = np.asarray(A, dtype=float)
    a11, a12, a22 = A[..., 0, 0], A[..., 0, 1] + A[..., 1, 0], A[..., 1, 1]
    return np.stack([q[k] * a11 + q[k + 1] * a12 + q[k + 2] * a22 for k in range(3)])


def quad_dot(c, A):
    """``T_ij A_ij`` of symmetric components ``c`` (3, ...) with ``(..., 2, 2)`` matrices."""
    A = np.asarray(A, dtype=float)
    return c[0] * A[..., 0, 0] + c[1] * (A[..., 0, 1] + A[..., 1, 0]) + c[2] * A[..., 1, 1]


def quad_matrix_sym(c, A):
    """Components of ``T A + A^T T`` (symmetric) for symmetric ``T`` of components
    ``c`` and ``(..., 2, 2)`` matrices ``A``."""
    A = np.asarray(A, dtype=float)
    t11, t12, t22 = c
    m11 = t11 * A[..., 0, 0] + t12 * A[..., 1, 0]
    m12 = t11 * A[..., 0, 1] + t12 * A[..., 1, 1]
    m21 = t12 * A[..., 0, 0] + t22 * A[..., 1, 0]
    m22 = t12 * A[..., 0, 1] + t22 * A[..., 1, 1]
    return np.stack([2 * m11, m12 + m21, 2 * m22])
