"""PSF moments across a chip: per-chip polynomial fits (paper section "Globular Clusters").

The paper corrects the star moments for the weight function and the camera
distortion, then "fitted a fifth order polynomial in chip position for each
moment component and for each chip".  :class:`PolynomialPSFField` (the
``"polynomial"`` :class:`ksbcore.psfmodel.PSFField`; also known as
:class:`PSFFieldModel`) does that for
any set of columns (by default the eight unweighted PSF moments ``p11, p12,
p22, p1111 ... p2222`` of :func:`ksbcore.psf_moments`), evaluates it at
galaxy positions, and reports residuals and k-fold cross-validated residuals
for diagnostics.

Each component ``c`` of chip ``k`` is

.. math::
    c(x, y) = \\sum_{p + q \\le n} a^{(k)}_{pq}\\, L_p(u)\\, L_q(v), \\qquad
    u = \\frac{x - x_c}{h},\\ v = \\frac{y - y_c}{h},

with ``L_p`` the Legendre polynomials, ``(x_c, y_c)`` the chip centre and
``h = (x_c, y_c)`` per axis (``(n - 1) / 2`` for a chip of ``n`` pixels), so
that pixel centres ``0 ... n - 1`` map onto [-1, 1] (399.5 px on an 800-px chip).  The span
of the basis is exactly that of the monomials ``x^p y^q``, ``p + q <= n``
("a polynomial of order n"); scaling to [-1, 1] and the Legendre basis only
keep the least-squares problem well conditioned (the monomial design of order
5 in raw pixels has a condition number ~1e17).  Stars have equal weight,
as in the paper.

Conventions (pixels, e): :mod:`ksbcore.conventions`.  Flags:
:mod:`ksbcore.flags`.
"""

import numpy as np
from astropy.table import Table

from . import flags as fl
from .errors import DataError, FitError
from .moment_kernels import single_blas_thread
from .psf import PSF_COLUMNS, psf_size_ellipticity
from .psfmodel import PASS_THROUGH, PSFField, register
from .wfpc2 import CHIP_SIZE

__all__ = ["PolynomialPSFField", "PSFFieldModel", "select_order", "polynomial_terms", "DEFAULT_ORDER",
           "CLIP_COLUMNS"]

DEFAULT_ORDER = 5  # the paper's fifth-order fit
_MAD_TO_SIGMA = 1.4826  # sigma of a Gaussian per median absolute deviation
#: Components whose residuals decide the sigma clipping by default: the
#: second-order moments that set ``P^a`` and ``g`` (eq:pij_decomp).  The
#: fourth-order ones are noisier with longer tails, and testing eight
#: components at once rejects far more than the outliers.
CLIP_COLUMNS = ("p11", "p12", "p22")


def polynomial_terms(order):
    """Degrees ``(p, q)`` of the basis terms ``L_p(u) L_q(v)``, ``p + q <= order``.

    ``(order + 1)(order + 2)/2`` terms: 21 for the paper's order 5.

    >>> polynomial_terms(2)
    [(0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2)]
    """
    if int(order) != order or order < 0:
        msg = f"order={order!r}: polynomial order must be a non-negative integer"
        raise DataError(msg)
    return [(p, d - p) for d in range(int(order) + 1) for p in range(d, -1, -1)]


def _design(u, v, order):
    """``(N, n_terms)`` design matrix of the Legendre products."""
    lu = np.polynomial.legendre.legvander(u, order)
    lv = np.polynomial.legendre.legvander(v, order)
    terms = polynomial_terms(order)
    p = np.array([t[0] for t in terms])
    q = np.array([t[1] for t in terms])
    return lu[:, p] * lv[:, q]


def _shape(chip_size):
    """``(nx, ny)`` pixels from a side (square chip) or a pair in pixel order."""
    nx, ny = (chip_size, chip_size) if np.ndim(chip_size) == 0 else chip_size
    return int(nx), int(ny)


@register
class PolynomialPSFField(PSFField):
    """Per-chip polynomial model of PSF moment components across the chip.

    Build it with :meth:`fit` (or :meth:`from_table`), evaluate with
    :meth:`evaluate`.

    Attributes
    ----------
    order : int
        Total polynomial order.
    columns : tuple of str
        The fitted components.
    coefficients : dict
        chip -> ``(n_terms, n_columns)`` Legendre coefficients (the columns'
        units).
    stars : astropy.table.Table or None
        The fit input, one row per input row in input order: ``x, y, chip``
        (and ``id``), the fitted columns, ``used`` (bool: in the final fit)
        and ``flags``: the input flags, plus ``STAR_REJECTED`` for stars the
        sigma clipping rejected, ``NONFINITE`` for rows with a non-finite
        value and ``OFF_IMAGE`` for positions off the chip.  Rows with nonzero
        input flags are never used.  ``None`` for a model read back with
        :meth:`from_table`.
    """

    kind = "polynomial"

    def __init__(self, coefficients, order, columns, chip_size=CHIP_SIZE, stars=None,
                 clip_sigma=None):
        self.coefficients = {int(c): np.asarray(a, dtype=float) for c, a in coefficients.items()}
        self.order = int(order)
        self.columns = tuple(columns)
        #: chip size (nx, ny), pixels in pixel order; ``chip_size`` is nx
        self.chip_shape = _shape(chip_size)
        self.chip_size = self.chip_shape[0]
        self.stars = stars
        self.clip_sigma = clip_sigma
        self.terms = polynomial_terms(self.order)
        for chip, a in self.coefficients.items():
            if a.shape != (len(self.terms), len(self.columns)):
                msg = (f"chip {chip}: coefficients have shape {a.shape}, expected "
                       f"({len(self.terms)}, {len(self.columns)}) for order {self.order}")
                raise DataError(msg)

    @property
    def chips(self):
        return list(self.coefficients)

    # -- geometry ------------------------------------------------------------

    def _scaled(self, x, y):
        hx, hy = ((n - 1) / 2.0 for n in self.chip_shape)
        return (np.asarray(x, float) - hx) / hx, (np.asarray(y, float) - hy) / hy

    def _on_chip(self, x, y):
        nx, ny = self.chip_shape
        with np.errstate(invalid="ignore"):
            return np.isfinite(x) & np.isfinite(y) & (x >= -0.5) & (x <= nx - 0.5) & (y >= -0.5) & (y <= ny - 0.5)

    # -- the PSFField interface ----------------------------------------------

    @classmethod
    def fit_stars(cls, stars, params, *, chips, chip_shape, images=None, gains=None):
        """The paper's fit: order ``params.fit_order``, clipping at
        ``params.clip_sigma`` (one chip shape for the chips fitted; moments need
        neither ``images`` nor ``gains``)."""
        shapes = {tuple(chip_shape(c)) for c in chips}
        if len(shapes) != 1:
            msg = f"chips {list(chips)} have different shapes {sorted(shapes)}: fit them separately"
            raise DataError(msg)
        return cls.fit(stars, order=int(params.fit_order), clip_sigma=params.clip_sigma, chips=list(chips),
                       chip_size=shapes.pop())

    def refit(self, stars):
        return type(self).fit(stars, self.columns, self.order, None, chip_size=self.chip_shape,
                              chips=[c for c in self.chips if np.any(np.asarray(stars["chip"]) == c)])

    def chip_summary(self, chip):
        return {"order": self.order, "n_terms": len(self.terms)}

    # -- fitting -------------------------------------------------------------

    @classmethod
    def fit(cls, table, columns=PSF_COLUMNS, order=DEFAULT_ORDER, clip_sigma=None, *,
            chip_col="chip", x_col="x", y_col="y", max_iter=10, chip_size=CHIP_SIZE, chips=None,
            clip_columns=None, clip_window=50):
        """Least-squares fit of each column, per chip, with optional sigma clipping.

        Parameters
        ----------
        table : astropy.table.Table
            One row per star: positions ``x, y`` (0-based chip pixels), a chip
            column, the ``columns`` to fit and ``flags`` (optional; rows with
            nonzero flags are not used).  E.g. a :func:`ksbcore.psf_moments`
            table corrected for the camera distortion.
        columns : sequence of str
            Components to fit; default the eight PSF moments ``p11 ... p2222``.
        order : int
            Total polynomial order (default 5, the paper's); ``(order+1)
            (order+2)/2`` terms per component.
        clip_sigma : float or None
            If given, iteratively reject stars whose standardised residual
            ``r_i / sqrt(1 - h_ii)`` in *any* component exceeds ``clip_sigma``
            robust standard deviations (1.4826 x the median absolute
            deviation of the residuals of all usable stars of the chip),
            refitting until the
            set of rejected stars stops changing or ``max_iter`` passes; every
            usable star is re-tested on each pass (rejected ones against the
            prediction, scaled by ``sqrt(1 + h_ii)``), so a star rejected
            while a worse outlier still pulled the fit is taken back.
            Rejected stars keep their row, with ``STAR_REJECTED`` set.
            ``h_ii`` is the star's leverage (up to ~0.5 near the chip corners
            at order 5): a residual ``r_i`` has variance ``sigma^2 (1 -
            h_ii)``, so the raw residual would let high-leverage outliers
            hide by pulling the fit.  If the table has a column ``snr``
            (signal-to-noise), the robust scale is that of the
            ``clip_window`` stars nearest in S/N, since faint stars'
            moments scatter more: one scale per chip would reject the faint
            stars for their noise (on the sample data: 3 of 4 stars of
            S/N < 100), not as outliers.
        chip_col, x_col, y_col : str
            Column names.
        max_iter : int
            Clipping passes.
        chip_size : int or (int, int)
            Chip side, or ``(nx, ny)`` in pixel order, pixels (default the
            WFPC2 chip, :data:`ksbcore.wfpc2.CHIP_SIZE`).
        chips : sequence of int or None
            Chips to fit; default every chip with a row in ``table``.
        clip_columns : sequence of str or None
            Components tested by the clipping; default those of
            :data:`CLIP_COLUMNS` that are fitted (else all).
        clip_window : int
            Stars per local robust scale when ``snr`` is given (at most all
            usable stars of the chip).

        Returns
        -------
        PolynomialPSFField

        Raises
        ------
        DataError
            Missing columns.
        FitError
            A chip has fewer usable stars than polynomial terms, or its stars
            do not constrain the polynomial (e.g. all on one line).
        """
        columns = tuple(columns)
        missing = [c for c in (x_col, y_col, chip_col, *columns) if c not in table.colnames]
        if missing:
            msg = f"PSF star table lacks column(s) {', '.join(missing)}"
            raise DataError(msg)
        if clip_sigma is not None and not clip_sigma > 0:
            msg = f"clip_sigma={clip_sigma!r}: must be a positive number of standard deviations"
            raise DataError(msg)
        terms = polynomial_terms(order)
        model = cls({}, order, columns, chip_size=chip_size, clip_sigma=clip_sigma)
        clip_columns = [c for c in columns if c in CLIP_COLUMNS] if clip_columns is None else list(clip_columns)
        clip_columns = clip_columns or list(columns)
        unknown = [c for c in clip_columns if c not in columns]
        if unknown:
            raise DataError(f"clip_columns {', '.join(unknown)} are not fitted columns")
        clip_index = [columns.index(c) for c in clip_columns]

        x = np.asarray(table[x_col], dtype=float)
        y = np.asarray(table[y_col], dtype=float)
        chip = np.asarray(table[chip_col])
        values = np.stack([np.asarray(table[c], dtype=float) for c in columns], -1)
        in_flags = (np.asarray(table["flags"], dtype=np.int64) if "flags" in table.colnames
                    else np.zeros(len(table), dtype=np.int64))
        flags = in_flags.copy()
        on_chip = model._on_chip(x, y)
        flags[~on_chip] |= fl.OFF_IMAGE
        snr = np.asarray(table["snr"], dtype=float) if "snr" in table.colnames else None
        finite = np.all(np.isfinite(values), axis=-1)
        flags[~finite] |= fl.NONFINITE
        usable = (in_flags == 0) & on_chip & finite
        used = np.zeros(len(table), dtype=bool)

        # One BLAS thread: these QR and least-squares problems are small (stars x terms), and a
        # threaded OpenBLAS makes them 30-300x slower on a busy machine (order 7, 36 terms: a
        # 1000 x 36 QR 1.3 ms on one thread, 430 ms on two at load 3); the bits are the same.
        with single_blas_thread():
            for c in (np.unique(chip) if chips is None else chips):
                sel = np.flatnonzero((chip == c) & usable)
                if sel.size < len(terms):
                    msg = (f"chip {c}: {sel.size} usable PSF stars (flags == 0, finite, on chip) "
                           f"for a polynomial of order {order} with {len(terms)} terms; "
                           "lower the order or add stars")
                    raise FitError(msg)
                u, v = model._scaled(x[sel], y[sel])
                A = _design(u, v, order)
                keep = np.ones(sel.size, dtype=bool)
                coef = _lstsq(A[keep], values[sel][keep], c, order)
                for _ in range(max_iter if clip_sigma is not None else 0):
                    new_keep = ~_clip(A, values[sel][:, clip_index], keep, coef[:, clip_index], clip_sigma,
                                  None if snr is None else snr[sel], clip_window)
                    if np.array_equal(new_keep, keep) or new_keep.sum() < len(terms):
                        break
                    keep = new_keep
                    coef = _lstsq(A[keep], values[sel][keep], c, order)
                flags[sel[~keep]] |= fl.STAR_REJECTED
                used[sel[keep]] = True
                model.coefficients[int(c)] = coef

        stars = Table({name: table[name] for name in PASS_THROUGH
                       if name in table.colnames and name not in (x_col, y_col, chip_col)})
        stars["x"], stars["y"], stars["chip"] = x, y, chip
        for k, c in enumerate(columns):
            stars[c] = values[:, k]
        stars["used"] = used
        stars["flags"] = flags
        model.stars = stars
        return model

    # -- evaluation ----------------------------------------------------------

    def evaluate(self, chip, x, y):
        """The model at chip positions.

        Parameters
        ----------
        chip : int or array_like of int
            Chip of each position (scalar or one per position).
        x, y : array_like
            0-based chip pixels, (x, y) order.

        Returns
        -------
        astropy.table.Table
            One row per position, in input order: ``x, y, chip``, the model
            ``columns`` and, when ``p11, p12, p22`` are among them, ``g``
            (pixels) and ``e1, e2`` (eq:pij_decomp, via
            :func:`ksbcore.psf.psf_size_ellipticity`), and ``flags``:
            ``PSF_INVALID`` (values NaN) where the position is off the chip
            or not finite, the chip was not fitted, or the model quadrupole is
            not positive definite there.
        """
        x = np.atleast_1d(np.asarray(x, dtype=float))
        y = np.atleast_1d(np.asarray(y, dtype=float))
        x, y = np.broadcast_arrays(x, y)
        chip = np.broadcast_to(np.asarray(chip), x.shape)
        out = np.full(x.shape + (len(self.columns),), np.nan)
        ok = self._on_chip(x, y)
        for c, coef in self.coefficients.items():
            sel = ok & (chip == c)
            if sel.any():
                u, v = self._scaled(x[sel], y[sel])
                out[sel] = _design(u, v, self.order) @ coef
        valid = ok & np.isin(chip, list(self.coefficients))
        table = Table({"x": x.copy(), "y": y.copy(), "chip": np.array(chip)})
        for k, c in enumerate(self.columns):
            table[c] = out[..., k]
        if {"p11", "p12", "p22"} <= set(self.columns):
            g, e1, e2 = psf_size_ellipticity(table["p11"], table["p12"], table["p22"])
            p11, p12, p22 = (np.asarray(table[n]) for n in ("p11", "p12", "p22"))
            with np.errstate(invalid="ignore"):
                valid &= (p11 > 0) & (p11 * p22 - p12**2 > 0)
            table["g"], table["e1"], table["e2"] = g, e1, e2
        for name in table.colnames[3:]:
            table[name] = np.where(valid, table[name], np.nan)
        table["flags"] = np.where(valid, 0, fl.PSF_INVALID).astype(np.int64)
        return table

    # -- persistence ---------------------------------------------------------

    def to_table(self):
        """The coefficients as a table (for :func:`ksbcore.io.write_table`).

        One row per chip and term: ``chip``, ``p``, ``q`` (Legendre degrees in
        u and v) and one column per component; ``meta`` holds ``psf_field``
        ("polynomial"), ``order``, ``columns``, ``chip_size`` (the side, or
        ``[nx, ny]``), ``basis`` and ``clip_sigma``.
        """
        rows = {"chip": [], "p": [], "q": []}
        vals = {c: [] for c in self.columns}
        for chip in sorted(self.coefficients):
            for t, (p, q) in enumerate(self.terms):
                rows["chip"].append(chip)
                rows["p"].append(p)
                rows["q"].append(q)
                for k, c in enumerate(self.columns):
                    vals[c].append(self.coefficients[chip][t, k])
        table = Table({**rows, **vals})
        nx, ny = self.chip_shape
        table.meta.update(psf_field=self.kind, order=self.order, columns=list(self.columns),
                          chip_size=nx if nx == ny else [nx, ny], clip_sigma=self.clip_sigma,
                          basis="sum a_pq L_p(u) L_q(v), u = (x - hx)/hx, v = (y - hy)/hy, h = (chip_size - 1)/2")
        return table

    @classmethod
    def from_table(cls, table):
        """Rebuild a model (without its stars) from :meth:`to_table` output."""
        meta = table.meta
        try:
            order, columns = int(meta["order"]), tuple(meta["columns"])
        except KeyError as err:
            msg = f"PSF model table lacks meta key {err.args[0]!r}; was it written by PolynomialPSFField.to_table?"
            raise DataError(msg) from None
        terms = polynomial_terms(order)
        coefficients = {}
        for chip in np.unique(np.asarray(table["chip"])):
            sub = table[np.asarray(table["chip"]) == chip]
            index = {(int(p), int(q)): i for i, (p, q) in enumerate(zip(sub["p"], sub["q"]))}
            if set(index) != set(terms):
                msg = f"PSF model table: chip {chip} does not hold the {len(terms)} terms of order {order}"
                raise DataError(msg)
            order_rows = [index[t] for t in terms]
            coefficients[int(chip)] = np.stack([np.asarray(sub[c], float)[order_rows] for c in columns], -1)
        return cls(coefficients, order, columns, chip_size=meta.get("chip_size", CHIP_SIZE),
                   clip_sigma=meta.get("clip_sigma"))


def _lstsq(A, b, chip, order):
    coef, _, rank, _ = np.linalg.lstsq(A, b, rcond=None)
    if rank < A.shape[1]:
        msg = (f"chip {chip}: the {A.shape[0]} star positions do not constrain a polynomial of "
               f"order {order} (rank {rank} < {A.shape[1]} terms); lower the order")
        raise FitError(msg)
    return coef


def _clip(A, values, keep, coef, clip_sigma, snr, window):
    """Stars to leave out of the next fit: those whose standardised residual
    exceeds ``clip_sigma`` robust sigmas in any component.

    Residuals of stars in the fit are divided by ``sqrt(1 - h)``, those of
    stars left out (predictions) by ``sqrt(1 + h)``, with ``h = a^T (A^T
    A)^-1 a`` from the QR of the kept design, so both have variance
    ``sigma^2``; the robust sigma (median absolute deviation) comes from all
    the usable stars of the chip, or with ``snr`` from the ``window`` nearest
    in S/N to each star.
    Every usable star is re-tested each pass, so one rejected while the fit
    was still pulled by a worse outlier comes back.
    """
    _, R = np.linalg.qr(A[keep])
    h = np.sum(np.linalg.solve(R.T, A.T) ** 2, axis=0)
    scale = np.sqrt(np.where(keep, np.maximum(1.0 - h, 1e-12), 1.0 + h))
    std = (values - A @ coef) / scale[:, None]
    # the MAD is robust by itself: taking it over the kept stars only would
    # shrink it at each pass (a truncated sample) and reject ever more
    if snr is None:
        med = np.median(std, axis=0)
        sigma = _MAD_TO_SIGMA * np.median(np.abs(std - med), axis=0)
    else:
        med, sigma = _local_robust_scale(std, np.nan_to_num(snr, nan=0.0, posinf=np.finfo(float).max), window)
    # a component fitted exactly (sigma = 0) says nothing about outliers
    return np.any((np.abs(std - med) > clip_sigma * sigma) & (sigma > 0), axis=-1)


def _local_robust_scale(std, snr, window):
    """Median and MAD sigma of ``std`` over the ``window`` rows nearest in
    ``snr`` to each row: arrays of the shape of ``std``."""
    order = np.argsort(snr, kind="stable")
    ref_snr, ref = snr[order], std[order]
    n = len(ref)
    w = min(int(window), n)
    start = np.clip(np.searchsorted(ref_snr, snr) - w // 2, 0, n - w)
    local = ref[start[:, None] + np.arange(w)]  # (rows, w, components)
    med = np.median(local, axis=1)
    return med, _MAD_TO_SIGMA * np.median(np.abs(local - med[:, None, :]), axis=1)


def select_order(table, orders=range(0, 7), columns=PSF_COLUMNS, *, k=5, rng=0, clip_sigma=None,
                 **fit_kwargs):
    """Choose the polynomial order by k-fold cross-validation.

    Each order is fitted (:meth:`PolynomialPSFField.fit`) and scored by its
    held-out residuals (:meth:`PolynomialPSFField.cross_validate`): per star, the
    mean over components of the squared held-out residual divided by that
    component's variance across the used stars; the score is the mean over
    stars, with its standard error.  The order chosen is the lowest whose
    score is within one standard error of the best (the "one-standard-error
    rule", Hastie, Tibshirani & Friedman, *Elements of Statistical Learning*
    7.10), which avoids chasing noise with extra terms.  Orders that cannot be
    fitted (too few stars on a chip) are skipped.

    Parameters
    ----------
    table, columns, clip_sigma, **fit_kwargs
        As :meth:`PolynomialPSFField.fit`.
    orders : iterable of int
        Candidate orders.
    k : int
        Folds.
    rng : int or numpy.random.Generator
        Seed for the folds; the same folds are used for every order.

    Returns
    -------
    best : int
        The chosen order.
    scores : astropy.table.Table
        ``order, n_terms, score, score_err`` (dimensionless; NaN for orders
        that could not be fitted).
    """
    rows = []
    seed = np.random.default_rng(rng).integers(2**63)
    for order in orders:
        try:
            model = PolynomialPSFField.fit(table, columns, order, clip_sigma, **fit_kwargs)
            cv = model.cross_validate(k, np.random.default_rng(seed))
        except FitError:
            rows.append({"order": order, "n_terms": len(polynomial_terms(order)),
                         "score": np.nan, "score_err": np.nan})
            continue
        used = np.asarray(cv["used"], bool)
        var = np.array([np.var(np.asarray(model.stars[c])[used]) for c in model.columns])
        var = np.where(var > 0, var, 1.0)
        per_star = np.mean(np.stack([np.asarray(cv["d" + c])[used] ** 2 for c in model.columns], -1) / var,
                           axis=-1)
        rows.append({"order": order, "n_terms": len(model.terms), "score": per_star.mean(),
                     "score_err": per_star.std(ddof=1) / np.sqrt(per_star.size)})
    scores = Table(rows=rows)
    ok = np.isfinite(np.asarray(scores["score"], float))
    if not ok.any():
        msg = f"no order in {list(orders)} could be fitted: too few usable stars"
        raise FitError(msg)
    s = np.asarray(scores["score"], float)
    best_i = int(np.nanargmin(s))
    limit = s[best_i] + scores["score_err"][best_i]
    best = int(min(o for o, val in zip(scores["order"], s) if np.isfinite(val) and val <= limit))
    return best, scores


#: The name the polynomial model had before the interface (kept for scripts).
PSFFieldModel = PolynomialPSFField
