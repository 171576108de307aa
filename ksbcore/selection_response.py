"""The response of the galaxy selection to shear (``noise_bias="renoise_selection"``).

Why
    The shear is averaged over the galaxies that pass a selection on their
    measured shapes: a positive-definite quadrupole (``|e| < 1`` with a
    positive trace, else ``NOT_POSITIVE_DEFINITE``) and ``|e| < e_max``.  A
    shear moves every shape by ``de_i = A_ij gamma_j``, so it moves galaxies
    across the selection's boundary as well, and the mean over the selected
    galaxies responds to the shear through the selection too.  Without noise
    that response is a property of the intrinsic shapes near the boundary;
    with noise, galaxies near it are kept in some realisations and not in
    others, and the per-galaxy noise-bias corrections (:mod:`ksbcore.renoise`)
    cannot see that: it is what they leave on small galaxies at S/N 20
    (``m`` -1.6%, ``validation/README``).

What it computes
    As metacalibration's selection response ``R_S`` (Sheldon & Huff 2017),
    but with the analytic response of each shape instead of re-measured
    sheared images: each galaxy's shape sheared by ``+-d`` along component
    ``j``, ``e + -d A[:, j]``, with ``A`` the shear columns of the matrix
    ``A_ij`` of section "Measurement of the Shear" (label ``ellip_shear``;
    :func:`response_matrix`), is tested against the same selection, and

    .. math::
        R_{S,j} = \\frac{\\langle e_j \\rangle_{S_j^+}
                 - \\langle e_j \\rangle_{S_j^-}}{2 d},

    the means of the *unsheared* shapes over the galaxies that the sheared
    shapes ``S_j^+-`` select.  The shear is then ``gamma_j = <e_j - b_j> /
    (<G_i - b_G> + R_{S,j})`` (:func:`ksbcore.shear.shear`).  It needs no
    copy of the data and no simulation; a galaxy far from the boundary
    contributes nothing, so ``R_S`` is zero when no galaxy is within ``2 d
    |A|`` of it.  The galaxies flagged only because their quadrupole is not
    positive definite are part of the sample it is computed on: a shear can
    move them into the selection.

The step
    ``d = 0.03`` (:data:`SELECTION_STEP`).  It must move enough galaxies
    across the boundary for the difference of means to be measured (at d =
    0.003 too few cross: +-43% per PSF in the validation grid), and it must
    be small for the finite difference to be the derivative (d = 0.01 gave
    a mean within its error, 1.7 times the scatter).  Measured with ``python
    validation/noise_bias.py --psf P --bin small --pairs 32 --noise-bias
    --renoise --common-noise --out-suffix rs`` (P = A-F), then ``python
    validation/grid_summary.py --runs rs``: small galaxies at S/N 20, noise
    bias of m -1.58% +- 0.09% with renoise, -0.29% +- 0.10% with renoise
    and R_S (-0.10% +- 0.20% on an independent scene, ``--seed 3000``).

What it leaves out, and where it is not enough
    ``A`` is evaluated at the *measured* shape and spinors, so the applied
    shear moves the noise with the galaxy (as metacalibration does when it
    shears a noisy image), whereas the sky's shear moves only the galaxy: an
    approximation that the validation grid measures, not a derivation.  Where
    many galaxies sit at the boundary it over-corrects: on the closed-form
    Gaussians of tests/test_selection_response.py, sigma 1.0 px through a
    1 px PSF at S/N 15 (4.7% of them flagged in some realisation), the noise
    bias of m goes from -9.2% (renoise) to +2.4% +- 0.9%; at 0.55% flagged
    (sigma 1.2 px, S/N 20) from -2.1% to +0.3% +- 0.2%.  The size
    subsample's own response (``d'`` changes with shear at second order in
    the shape) is not included, nor the noise of ``R_S`` in the quoted error
    of the shear (it adds ~10% to the scatter over realisations in the
    validation; :func:`selection_response` returns its own error).  The
    sample data's small galaxies (``ksbcore run --method exact --noise-bias
    renoise_selection --shear-sample small``) have ``R_S`` = -0.13 +- 0.06,
    -0.20 +- 0.07 against ``G`` = 1.09: their S/N is lower than the
    validation's, and more of them sit at the boundary.
"""

import numpy as np

from . import diagnostics as dg
from . import flags as F
from .errors import DataError

__all__ = ["SELECTION_STEP", "RAW_SPINORS", "SELECTION_COLUMNS", "response_matrix", "selection_response",
           "selectable_shapes", "sample_response"]

#: Applied shear ``d`` of the finite difference (module docstring).
SELECTION_STEP = 0.03
#: The spinor columns of a moments table (section "rotations") that :func:`response_matrix` takes.
RAW_SPINORS = ("lam", "mu1", "mu2", "nu1", "nu2")


def response_matrix(e1, e2, lam, mu1, mu2, nu1, nu2):
    """The shear columns of ``A_ij`` (section "Measurement of the Shear", ``ellip_shear``):
    ``de_i = A_ij gamma_j`` for each galaxy; ``(n, 2, 2)`` indexed ``[galaxy, i, j]``.

    ``lam, mu, nu`` are the galaxy's spinors (section "rotations") at the same
    stage as ``e``, dimensionless."""
    e1, e2, lam, mu1, mu2, nu1, nu2 = (np.asarray(v, float) for v in (e1, e2, lam, mu1, mu2, nu1, nu2))
    a11 = 2 - 2 * e1**2 - e1 * mu1 - 0.5 * lam - 0.5 * nu1
    a12 = -2 * e1 * e2 - e1 * mu2 - 0.5 * nu2
    a21 = -2 * e1 * e2 - e2 * mu1 - 0.5 * nu2
    a22 = 2 - 2 * e2**2 - e2 * mu2 - 0.5 * lam + 0.5 * nu1
    return np.stack([np.stack([a11, a12], -1), np.stack([a21, a22], -1)], -2)


def selection_response(e, A, selectable, cut, step=SELECTION_STEP):
    """``R_S`` of the selection ``selectable & |e| < cut`` (module docstring), per component.

    Parameters
    ----------
    e : array_like, shape (n, 2)
        The shapes the selection is made on (the galaxies' measured ``e1, e2``).
    A : array_like, shape (n, 2, 2)
        Their shear response, :func:`response_matrix`.
    selectable : array_like of bool, shape (n,)
        The part of the selection that does not depend on the shape (the
        galaxy's other flags, its size sample, a positive quadrupole trace).
        Rows with a non-finite ``e`` or ``A`` cannot be selected.
    cut : float
        The selection keeps ``|e| < cut`` (the smaller of ``e_max`` and 1,
        where the quadrupole stops being positive definite).
    step : float
        The applied shear ``d``.

    Returns
    -------
    response, error : numpy.ndarray, shape (2,)
        ``R_S1, R_S2`` (dimensionless, to add to ``G``), NaN for a component
        where a sheared selection keeps no galaxy; and their standard errors
        from the galaxies that cross the boundary, ``sqrt(sum (e_j -
        <e_j>)^2) / (2 d N)`` over the galaxies that one sheared selection
        keeps and the other does not (each crossing is an independent event
        to this order; ``N`` the mean number kept).
    """
    e, A = np.asarray(e, float), np.asarray(A, float)
    selectable = np.asarray(selectable, bool)
    n = len(selectable)
    if e.shape != (n, 2) or A.shape != (n, 2, 2):
        raise DataError(f"selection_response: e {e.shape}, A {A.shape} and selectable ({n},) do not match")
    if not step > 0:
        raise DataError(f"selection_response: step must be positive, got {step!r}")
    selectable = selectable & np.isfinite(e).all(1) & np.isfinite(A).all((1, 2))
    e = np.where(selectable[:, None], e, 0.0)
    A = np.where(selectable[:, None, None], A, 0.0)
    response, error = np.full(2, np.nan), np.full(2, np.nan)
    for j in range(2):
        kept = [selectable & (np.hypot(*(e + sign * step * A[:, :, j]).T) < cut) for sign in (1.0, -1.0)]
        if not (kept[0].any() and kept[1].any()):
            continue
        response[j] = (e[kept[0], j].mean() - e[kept[1], j].mean()) / (2 * step)
        crossing = kept[0] ^ kept[1]
        centre = e[kept[0] | kept[1], j].mean()
        n_kept = 0.5 * (kept[0].sum() + kept[1].sum())
        error[j] = np.sqrt(((e[crossing, j] - centre) ** 2).sum()) / (2 * step * n_kept)
    return response, error


#: Raw columns :func:`selectable_shapes` needs beside the final stage's (:meth:`ksbcore.pipeline.Pipeline.galaxies`).
SELECTION_COLUMNS = ("e1", "e2", "d2", "dprime", *RAW_SPINORS)


def selectable_shapes(galaxies, chips, sample, size_cuts):
    """The shape each galaxy of a corrected catalogue is selected on ``(n, 2)``, its response
    ``A`` (:func:`response_matrix`, ``(n, 2, 2)``) and whether a shear could bring it into the
    selection ``(n,)``: its chip is in ``chips``, its raw ``d'`` in the size ``sample`` ("small",
    "large" or "all", with ``size_cuts = (small_range, large_min)``, pixels), its quadrupole trace
    positive, and it has no :data:`ksbcore.flags.BAD_MOMENTS` bit but ``NOT_POSITIVE_DEFINITE``.

    A galaxy is selected on its final-stage ``e1_dai, e2_dai`` with the final spinors; one
    flagged only ``NOT_POSITIVE_DEFINITE`` has no final stage (the corrections skip it) and is
    taken at its raw shape and spinors, which the camera-distortion stage would move by O(phi),
    about 1e-3."""
    missing = [c for c in SELECTION_COLUMNS if c not in galaxies.colnames]
    if missing:
        raise DataError(f"noise_bias='renoise_selection': the galaxies lack {', '.join(missing)} (the raw "
                        "spinors, kept by a run with that noise_bias)")
    flags = np.asarray(galaxies["flags"], np.int64)
    final = np.stack([np.asarray(galaxies["e1_dai"], float), np.asarray(galaxies["e2_dai"], float)], -1)
    raw = np.stack([np.asarray(galaxies["e1"], float), np.asarray(galaxies["e2"], float)], -1)
    has_final = np.isfinite(final).all(1)
    not_positive_definite = (flags & F.NOT_POSITIVE_DEFINITE) != 0
    shape = np.where(has_final[:, None], final, np.where(not_positive_definite[:, None], raw, np.nan))
    A = np.where(has_final[:, None, None],
                 response_matrix(*final.T, *(np.asarray(galaxies[f"{k}_final"], float) for k in RAW_SPINORS)),
                 response_matrix(*raw.T, *(np.asarray(galaxies[k], float) for k in RAW_SPINORS)))
    with np.errstate(invalid="ignore"):
        positive_trace = np.asarray(galaxies["d2"], float) > 0
    selectable = ((flags & F.BAD_MOMENTS & ~F.NOT_POSITIVE_DEFINITE) == 0) & positive_trace
    selectable &= np.isin(galaxies["chip"], chips)
    if sample != "all":
        if size_cuts is None:
            raise DataError(f"noise_bias='renoise_selection': the {sample} galaxies' size cuts are needed "
                            "(size_cuts=(small_range, large_min))")
        small_range, large_min = size_cuts
        selectable &= dg.subsample_masks(galaxies["dprime"], None, small_range, large_min)[sample]
    return shape, A, selectable


def sample_response(galaxies, chips, sample, size_cuts, e_max, step=SELECTION_STEP):
    """``R_S`` of a corrected catalogue's shear sample: :func:`selectable_shapes`, then
    :func:`selection_response` with the shear sample's cut on the final ``|e|``.

    Returns
    -------
    dict
        ``R_S1, R_S2`` and their errors ``R_S1_err, R_S2_err``, the ``step`` and the number of
        ``candidates`` (galaxies a shear could bring into the selection): what
        :func:`ksbcore.shear.shear_table` records in ``meta["selection_response"]``.
    """
    shape, A, selectable = selectable_shapes(galaxies, chips, sample, size_cuts)
    # the selection keeps |e| < e_max, and nothing whose quadrupole is not positive definite (|e| >= 1)
    response, error = selection_response(shape, A, selectable, min(e_max, 1.0), step)
    return {"R_S1": float(response[0]), "R_S2": float(response[1]), "R_S1_err": float(error[0]),
            "R_S2_err": float(error[1]), "step": step, "candidates": int(selectable.sum())}
