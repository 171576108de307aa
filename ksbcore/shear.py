"""The shear of an ensemble of corrected galaxies (paper section "Measurement of the Shear").

A weak distortion changes the mean corrected ellipticity by
``<e_i> = G gamma_i`` (eq:epsilon_gamma) with the shear susceptibility

.. math::
    G = G_1 = 2 - \\langle e^2 \\rangle - \\tfrac12 \\langle \\lambda \\rangle
        - \\tfrac12 \\langle e \\cdot \\mu \\rangle,
    \\qquad G_2 = \\tfrac12 \\langle e \\times \\mu \\rangle,

``e . mu = e1 mu1 + e2 mu2``, ``e x mu = e1 mu2 - e2 mu1``, where the spinors
``lambda, mu`` are those of the corrected moments (normalised with
``omega_g``).  ``G_2`` is parity-odd and vanishes for a population with no
handedness; it is reported as a check, not used.  The shear is
``gamma = <e> / G`` (eq:gamma_epsilon).  For round unweighted sources
``G = 2``.  Conventions: :mod:`ksbcore.conventions`.
"""

import numpy as np

from .errors import DataError

__all__ = ["shear", "SHEAR_KEYS"]

#: Keys of the dict :func:`shear` returns.
SHEAR_KEYS = ("n", "n_rejected", "G", "G_err", "G2", "G2_err", "gamma1", "gamma2", "gamma1_err", "gamma2_err",
              "gamma1_err_full", "gamma2_err_full", "e1_mean", "e2_mean", "e1_err", "e2_err", "sigma_e")
_NEEDED = ("e1", "e2", "lam", "mu1", "mu2", "flags")


def _mean_and_error(x, w):
    """Weighted mean and its standard error ``sqrt(n/(n-1) sum w^2 (x - m)^2) / sum w``."""
    sw = w.sum()
    m = (w * x).sum() / sw
    n = len(x)
    if n < 2:
        return m, np.nan
    return m, np.sqrt(n / (n - 1) * (w**2 * (x - m) ** 2).sum()) / sw


def shear(corrected, *, weights=None):
    """Shear susceptibility and shear of an ensemble (eq:epsilon_gamma, eq:gamma_epsilon).

    Parameters
    ----------
    corrected : astropy.table.Table or dict of arrays
        Corrected galaxies (:func:`ksbcore.correct`): columns ``e1, e2, lam,
        mu1, mu2, flags``.
    weights : array_like, optional
        Per-galaxy weights (default equal).  Rows with non-finite or negative
        weights are rejected.

    Returns
    -------
    dict
        ``n``: galaxies used; ``n_rejected``: rows excluded because
        ``flags != 0`` or a needed value (or weight) is not finite -- never
        dropped silently;
        ``G``, ``G2``: susceptibilities (above) with ``G_err``, ``G2_err`` the
        standard errors of the means of the per-galaxy terms;
        ``gamma1, gamma2 = <e1>/G, <e2>/G``;
        ``gamma1_err, gamma2_err``: 1-sigma, the standard error of ``<e>``
        divided by ``G`` -- the scatter of ``G`` is **not** included (it is a
        second-order effect for a small shear);
        ``gamma1_err_full, gamma2_err_full``: the delta-method error of the
        ratio ``<e>/<G_i>``, which does include ``G``'s scatter and its
        correlation with ``e``;
        ``e1_mean, e2_mean, e1_err, e2_err``: the mean ellipticity and its
        standard error; ``sigma_e``: ``sqrt(<e1^2 + e2^2>/2)`` about zero.
        Values are NaN when ``n`` is 0 (errors when ``n`` < 2).

    Examples
    --------
    Round unweighted sources (``lambda = mu = 0``) have ``G = 2``:

    >>> r = shear({"e1": [0.04, 0.02], "e2": [0.0, 0.0], "lam": [0.0, 0.0],
    ...            "mu1": [0.0, 0.0], "mu2": [0.0, 0.0], "flags": [0, 0]})
    >>> print(round(r["G"], 4), round(r["gamma1"], 6), r["n"], r["n_rejected"])
    1.999 0.015008 2 0
    """
    names = corrected.colnames if hasattr(corrected, "colnames") else list(corrected)
    missing = [c for c in _NEEDED if c not in names]
    if missing:
        msg = f"corrected table lacks column(s) {', '.join(missing)}"
        raise DataError(msg)
    cols = {c: np.asarray(corrected[c], dtype=float) for c in _NEEDED if c != "flags"}
    flags = np.asarray(corrected["flags"])
    n_rows = len(flags)
    w = np.ones(n_rows) if weights is None else np.asarray(weights, dtype=float)
    if w.shape != (n_rows,):
        msg = f"weights must have one value per row ({n_rows}), got shape {w.shape}"
        raise DataError(msg)
    good = (flags == 0) & np.isfinite(w) & (w >= 0)
    for values in cols.values():
        good &= np.isfinite(values)
    good &= w > 0
    n = int(good.sum())
    out = dict.fromkeys(SHEAR_KEYS, np.nan)
    out.update(n=n, n_rejected=int(n_rows - n))
    if n == 0:
        return out
    e1, e2, lam, mu1, mu2 = (cols[c][good] for c in ("e1", "e2", "lam", "mu1", "mu2"))
    w = w[good]
    # Per-galaxy terms whose means are G and G2.
    G_i = 2.0 - (e1**2 + e2**2) - 0.5 * lam - 0.5 * (e1 * mu1 + e2 * mu2)
    G2_i = 0.5 * (e1 * mu2 - e2 * mu1)
    G, G_err = _mean_and_error(G_i, w)
    G2, G2_err = _mean_and_error(G2_i, w)
    out.update(G=G, G_err=G_err, G2=G2, G2_err=G2_err)
    sw = w.sum()
    for k, e in (("1", e1), ("2", e2)):
        m, err = _mean_and_error(e, w)
        gamma = m / G
        out[f"e{k}_mean"], out[f"e{k}_err"] = m, err
        out[f"gamma{k}"], out[f"gamma{k}_err"] = gamma, err / abs(G)
        if n > 1:
            # Linearised ratio of means: d(gamma) = (de - gamma dG) / G.
            resid = (e - m) - gamma * (G_i - G)
            out[f"gamma{k}_err_full"] = np.sqrt(n / (n - 1) * (w**2 * resid**2).sum()) / sw / abs(G)
    out["sigma_e"] = float(np.sqrt((w * (e1**2 + e2**2)).sum() / sw / 2))
    return {k: (float(v) if k not in ("n", "n_rejected") else v) for k, v in out.items()}

