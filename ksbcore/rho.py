"""Rho statistics of a PSF-field model: spatial correlations of its errors at the stars.

Why
    The moment-space residuals of a PSF model (star minus model, per star)
    say how large its errors are; the rho statistics say how they correlate
    across the field, which is what a shear correlation function inherits
    (Rowe 2010, MNRAS 404, 350: rho1, rho2; Jarvis et al. 2016, MNRAS 460,
    2245, eqs. 3-7: rho3 to rho5 for the size error).  With ``e`` the model
    PSF ellipticity at a star, ``de = e_star - e_model``, ``T = p11 + p22`` the
    star's size (unweighted second moments, pixels^2) and ``dT = T_star -
    T_model``::

        rho1(r) = < de*(x)          de(x + r)          >
        rho2(r) = < e*(x)           de(x + r)          >
        rho3(r) = < (e dT/T)*(x)    (e dT/T)(x + r)    >
        rho4(r) = < de*(x)          (e dT/T)(x + r)    >
        rho5(r) = < e*(x)           (e dT/T)(x + r)    >

    each as ``xi_+ = Re <a* b>`` (rotation invariant) and ``xi_- = Re <a b
    exp(-4 i phi)>`` (``phi`` the position angle of the separation,
    counter-clockwise from +x), over pairs of distinct stars in logarithmic
    separation bins: the estimators of TreeCorr's ``GGCorrelation`` with
    unit weights (``bin_slop = 0, angle_slop = 0``), which the tests check.  A model that is
    right at the stars gives rho1 = rho3 = rho4 = 0 beyond the stars' noise.

Ellipticity convention
    ``e`` is ksbcore's (:mod:`ksbcore.conventions`): the *distortion*
    ``chi = (p11 - p22, 2 p12) / (p11 + p22)`` (Rowe 2010's form), not the
    shear-like ``g = (a - b)/(a + b) e^{2 i theta}`` that Jarvis et al. 2016,
    Piff and TreeCorr's shear catalogues use.  ``chi = 2 g / (1 + |g|^2)``,
    so for the small ellipticities of a PSF ``chi ~ 2 g``: every rho here is
    about 4 times the shear-convention value (all five are quadratic in
    ellipticities), and compares with shear correlations ``xi_+(gamma)``
    through ``e ~ 2 gamma`` (eq:gamma_epsilon with ``G ~ 2``).  ``e2`` has
    the same sign in both (positive for a major axis along x = y).

Pairs
    The PSF model lives in chip pixels, one per chip: pairs are formed
    within one chip of one star field (one exposure), separations in
    pixels.  Errors: shot noise (TreeCorr's ``var_method="shot"``,
    ``2 var_a var_b / n_pairs``, which ignores the pairs' correlation) or a
    jackknife over the (field, chip) groups (needs at least 2 groups
    with pairs in the bin).  O(N^2) pair counts, batched in row chunks:
    a few thousand stars per chip take well under a second.
"""

import numpy as np
from astropy.table import Table

from .errors import DataError

__all__ = ["correlate", "rho_statistics_from_stars", "rho_statistics", "RHO_NAMES", "DEFAULT_BINS"]

#: Physical names of rho1 ... rho5 (for legends and hovers).
RHO_NAMES = {
    1: "rho1 = <de* de>: ellipticity error auto-correlation",
    2: "rho2 = <e* de>: PSF ellipticity x ellipticity error",
    3: "rho3 = <(e dT/T)* (e dT/T)>: size error auto-correlation",
    4: "rho4 = <de* (e dT/T)>: ellipticity error x size error",
    5: "rho5 = <e* (e dT/T)>: PSF ellipticity x size error",
}
#: Default separation bins: (min_sep, max_sep, nbins), pixels (10 px, closer PSF stars are blends, to the
#: length of a WFPC2 chip's diagonal).
DEFAULT_BINS = (10.0, 1131.0, 7)
_CHUNK_PAIRS = 2_000_000  # pair separations held at once


def _bins(min_sep, max_sep, nbins):
    if not (np.isfinite(min_sep) and np.isfinite(max_sep) and 0 < min_sep < max_sep):
        raise DataError(f"separation bins: need 0 < min_sep < max_sep, got {min_sep!r}, {max_sep!r}")
    if int(nbins) != nbins or nbins < 1:
        raise DataError(f"nbins={nbins!r}: must be a positive integer")
    return float(min_sep), float(max_sep), int(nbins)


def correlate(x, y, quantities, pairs, *, groups=None, bins=DEFAULT_BINS):
    """Two-point correlations ``xi_+, xi_-`` of complex (spin-2) quantities at the same points.

    Parameters
    ----------
    x, y : (N,) array_like
        Positions, pixels.
    quantities : dict of str -> (N,) complex array
        Spin-2 values per point (``e1 + 1j e2``).
    pairs : sequence of (str, str)
        Which correlations ``<a* b>`` to compute (names of ``quantities``;
        ``(a, a)`` is an auto-correlation).
    groups : (N,) array_like, optional
        Group label per point: only pairs within a group are counted (and
        the jackknife leaves one group out).  Default: one group.
    bins : (min_sep, max_sep, nbins)
        Logarithmic bins of separation, pixels; a pair at ``r`` is in bin
        ``floor(nbins log(r/min_sep) / log(max_sep/min_sep))``.

    Returns
    -------
    dict
        ``edges`` (nbins + 1,), ``npairs`` (nbins,: unordered pairs),
        ``sum_r, sum_logr`` (over ordered pairs), and per group the sums over
        ordered pairs: ``group_pairs`` (G, nbins), ``group_xip`` and
        ``group_xim`` dicts of (G, nbins) arrays keyed by the pair; ``labels``.
    """
    min_sep, max_sep, nbins = _bins(*bins)
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    groups = np.zeros(x.size, int) if groups is None else np.asarray(groups)
    if not (x.shape == y.shape == groups.shape and x.ndim == 1):
        raise DataError(f"x, y and groups must be 1-d of one length, got {x.shape}, {y.shape}, {groups.shape}")
    values = {k: np.asarray(v, complex) for k, v in quantities.items()}
    for name, v in values.items():
        if v.shape != x.shape:
            raise DataError(f"quantity {name!r} has shape {v.shape}, positions {x.shape}")
    ok = np.isfinite(x) & np.isfinite(y)
    for v in values.values():
        ok &= np.isfinite(v)
    labels = list(dict.fromkeys(groups[ok].tolist()))
    log_min, dlog = np.log(min_sep), np.log(max_sep / min_sep) / nbins
    shape = (len(labels), nbins)
    out = {"edges": min_sep * np.exp(dlog * np.arange(nbins + 1)), "labels": labels,
           "group_pairs": np.zeros(shape), "sum_r": np.zeros(nbins), "sum_logr": np.zeros(nbins),
           "group_xip": {p: np.zeros(shape) for p in pairs}, "group_xim": {p: np.zeros(shape) for p in pairs}}
    for g, label in enumerate(labels):
        idx = np.flatnonzero(ok & (groups == label))
        gx, gy = x[idx], y[idx]
        gv = {k: v[idx] for k, v in values.items()}
        step = max(1, _CHUNK_PAIRS // max(idx.size, 1))
        for start in range(0, idx.size, step):
            rows = slice(start, start + step)
            dx = gx[None, :] - gx[rows, None]
            dy = gy[None, :] - gy[rows, None]
            r = np.hypot(dx, dy)
            with np.errstate(divide="ignore", invalid="ignore"):
                k = np.floor((np.log(r) - log_min) / dlog)
            inside = (r > 0) & (k >= 0) & (k < nbins)
            k = k[inside].astype(int)
            r_in = r[inside]
            out["group_pairs"][g] += np.bincount(k, minlength=nbins)
            out["sum_r"] += np.bincount(k, r_in, minlength=nbins)
            out["sum_logr"] += np.bincount(k, np.log(r_in), minlength=nbins)
            # exp(-4 i phi) of the separation; the same for (i, j) and (j, i)
            rot = ((dx[inside] - 1j * dy[inside]) / r_in) ** 4
            cols = np.broadcast_to(np.arange(idx.size), dx.shape)[inside]
            rws = np.broadcast_to(np.arange(idx.size)[rows, None], dx.shape)[inside]
            for a, b in pairs:
                va, vb = gv[a][rws], gv[b][cols]
                out["group_xip"][(a, b)][g] += np.bincount(k, (np.conj(va) * vb).real, minlength=nbins)
                out["group_xim"][(a, b)][g] += np.bincount(k, (va * vb * rot).real, minlength=nbins)
    out["npairs"] = out["group_pairs"].sum(0) / 2
    return out


def _shot_variance(values, ok):
    """Per-component variance of a spin-2 quantity about its mean, TreeCorr's ``varg``:
    sum |v - <v>|^2 / (2 N)."""
    v = values[ok]
    return float(np.sum(np.abs(v - v.mean()) ** 2) / (2 * v.size)) if v.size else np.nan


def _jackknife(sums, counts):
    """Leave-one-group-out variance of ``sum / count`` per bin (NaN with < 2 usable groups)."""
    total_s, total_n = sums.sum(0), counts.sum(0)
    with np.errstate(divide="ignore", invalid="ignore"):
        loo = (total_s[None] - sums) / (total_n[None] - counts)
    usable = (total_n[None] - counts) > 0  # a group without pairs in the bin leaves the estimate as it is
    n = usable.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(usable, loo, 0.0).sum(0) / n
        var = (n - 1) / n * np.where(usable, (loo - mean) ** 2, 0.0).sum(0)
    return np.where(n >= 2, var, np.nan)


def rho_statistics_from_stars(x, y, e1, e2, de1, de2, T, dT, *, groups=None, bins=DEFAULT_BINS, errors="shot"):
    """rho1 ... rho5 (module docstring) from per-star model ellipticities and errors.

    Parameters
    ----------
    x, y : (N,) array_like
        Star positions, pixels.
    e1, e2 : (N,) array_like
        The model's PSF ellipticity at each star (:mod:`ksbcore.conventions`).
    de1, de2 : (N,) array_like
        Star minus model ellipticity.
    T, dT : (N,) array_like
        The star's size ``p11 + p22`` and star minus model size, pixels^2.
    groups : (N,) array_like, optional
        Pairs only within a group (e.g. one per star field and chip); the
        jackknife's units.
    bins : (min_sep, max_sep, nbins)
        Logarithmic separation bins, pixels.
    errors : {"shot", "jackknife"}
        Which error ``xip_err, xim_err`` hold.

    Returns
    -------
    astropy.table.Table
        One row per (rho, bin): ``rho`` (1-5), ``name``, ``bin``,
        ``r_min, r_max`` (bin edges), ``r_nom`` (geometric bin centre),
        ``r_mean`` (mean separation of its pairs; NaN without pairs),
        ``meanlogr`` (mean ln r), ``npairs`` (unordered star pairs), ``xip,
        xip_err, xim, xim_err`` (dimensionless; NaN without pairs).  Stars
        with a non-finite input are left out (``meta["n_stars"]`` counts
        those used); ``meta["errors"]``, ``meta["convention"]``.
    """
    if errors not in ("shot", "jackknife"):
        raise DataError(f"errors={errors!r}: must be 'shot' or 'jackknife'")
    arrays = [np.asarray(a, float) for a in (x, y, e1, e2, de1, de2, T, dT)]
    shapes = {a.shape for a in arrays}
    if len(shapes) != 1 or arrays[0].ndim != 1:
        raise DataError(f"rho statistics: x, y, e1, e2, de1, de2, T, dT must be 1-d of one length, got {shapes}")
    x, y, e1, e2, de1, de2, T, dT = arrays
    e = e1 + 1j * e2
    with np.errstate(divide="ignore", invalid="ignore"):
        w = e * dT / np.where(T > 0, T, np.nan)
    q = {"e": e, "de": de1 + 1j * de2, "w": w}
    pairs = {1: ("de", "de"), 2: ("e", "de"), 3: ("w", "w"), 4: ("de", "w"), 5: ("e", "w")}
    c = correlate(x, y, q, list(pairs.values()), groups=groups, bins=bins)
    ok = np.isfinite(x) & np.isfinite(y) & np.all([np.isfinite(v) for v in q.values()], axis=0)
    var = {k: _shot_variance(v, ok) for k, v in q.items()}
    ordered = c["group_pairs"].sum(0)
    edges = c["edges"]
    rows = []
    with np.errstate(divide="ignore", invalid="ignore"):
        r_mean = np.where(ordered > 0, c["sum_r"] / ordered, np.nan)
        meanlogr = np.where(ordered > 0, c["sum_logr"] / ordered, np.nan)
        for n, (a, b) in pairs.items():
            xip = np.where(ordered > 0, c["group_xip"][(a, b)].sum(0) / ordered, np.nan)
            xim = np.where(ordered > 0, c["group_xim"][(a, b)].sum(0) / ordered, np.nan)
            if errors == "shot":
                # independent terms: unordered pairs for an auto-correlation, ordered for a cross
                terms = ordered / 2 if a == b else ordered
                xip_err = xim_err = np.where(ordered > 0, np.sqrt(2 * var[a] * var[b] / terms), np.nan)
            else:
                xip_err = np.sqrt(_jackknife(c["group_xip"][(a, b)], c["group_pairs"]))
                xim_err = np.sqrt(_jackknife(c["group_xim"][(a, b)], c["group_pairs"]))
            for k in range(len(edges) - 1):
                rows.append((n, RHO_NAMES[n], k, edges[k], edges[k + 1], np.sqrt(edges[k] * edges[k + 1]),
                             r_mean[k], meanlogr[k], c["npairs"][k], xip[k], xip_err[k], xim[k], xim_err[k]))
    table = Table(rows=rows, names=("rho", "name", "bin", "r_min", "r_max", "r_nom", "r_mean", "meanlogr",
                                    "npairs", "xip", "xip_err", "xim", "xim_err"),
                  dtype=(int, str, int, float, float, float, float, float, float, float, float, float, float))
    for name in ("r_min", "r_max", "r_nom", "r_mean"):
        table[name].unit = "pix"
    table.meta.update(n_stars=int(ok.sum()), errors=errors, n_groups=len(c["labels"]),
                      convention="e = (p11 - p22, 2 p12) / (p11 + p22) (distortion; ~2x the shear-like g, "
                                 "so rho ~4x the shear-convention values); T = p11 + p22")
    return table


def rho_statistics(model, *, residuals=None, groups=None, bins=DEFAULT_BINS, errors="shot"):
    """rho1 ... rho5 of a PSF-field model (:class:`ksbcore.psfmodel.PSFField`) at its stars.

    Parameters
    ----------
    model : ksbcore.psfmodel.PSFField
        A fitted model whose columns include ``p11, p12, p22`` (the moment
        polynomial and the pixel model both do) and that carries its stars.
    residuals : astropy.table.Table, optional
        Star-minus-model residuals to correlate, :meth:`PSFField.residuals`
        (the default: the in-sample residuals of the stars used in the fit)
        or :meth:`PSFField.cross_validate` (held-out ones: a model fitting
        its stars' noise shows up there, not in-sample).  Rows with
        ``used`` False are left out.
    groups : (N,) array_like or None
        Group of each row of ``model.stars`` (pairs only within one); default
        the ``field`` column of the stars with the chip when there is one,
        else the chip.
    bins, errors
        As :func:`rho_statistics_from_stars`.

    Returns
    -------
    astropy.table.Table
        As :func:`rho_statistics_from_stars`; ``meta["psf_field"]`` is the
        model's kind.
    """
    if not {"p11", "p12", "p22"} <= set(model.columns):
        raise DataError(f"rho statistics need a PSF model of p11, p12, p22; this one models {model.columns}")
    model._require_stars()
    res = model.residuals() if residuals is None else residuals
    stars = model.stars
    if len(res) != len(stars):
        raise DataError(f"residual table has {len(res)} rows, the model {len(stars)} stars")
    chip = np.asarray(stars["chip"])
    if groups is None:
        field = np.asarray(stars["field"]).astype(str) if "field" in stars.colnames else np.full(len(stars), "")
        groups = np.char.add(np.char.add(field, "/"), chip.astype(str))
    groups = np.asarray(groups)
    used = np.asarray(res["used"], bool)
    T = np.asarray(stars["p11"], float) + np.asarray(stars["p22"], float)
    dT = np.asarray(res["dp11"], float) + np.asarray(res["dp22"], float)

    def pick(values):
        return np.where(used, np.asarray(values, float), np.nan)
    table = rho_statistics_from_stars(pick(stars["x"]), pick(stars["y"]), pick(res["model_e1"]),
                                      pick(res["model_e2"]), pick(res["de1"]), pick(res["de2"]), pick(T),
                                      pick(dT), groups=groups, bins=bins, errors=errors)
    table.meta["psf_field"] = model.kind
    return table
