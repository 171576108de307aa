"""Moment tensors: packing to and from table columns, and the symmetriser.

Corrections are written with full tensors, shape ``(N, 2, 2)`` for ``J_ij``
and ``(N, 2, 2, 2, 2)`` for ``J_ijkl`` (index 0 = x, 1 = y, see
:mod:`ksbcore.conventions`), so that the paper's index expressions become
``numpy.einsum`` calls.  Tables hold only the independent components.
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
