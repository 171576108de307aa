"""The pixel-level PSF of a data set: effective PSFs varying across each chip, their order by cross-validation.

:class:`ksbcore.epsf.PixelPSFField` fits one image's effective PSF whose pixel
values are polynomials of order ``n`` in position.  Here:

- :func:`build_psf_image`, the public entry point for one PSF from one image;
- :func:`cross_validate`, held-out star residuals: each fold of the stars is
  left out of the PSF fit and then fitted (flux and position only) with the
  PSF of the others, so its ``chi2`` measures the model's error at a new
  position plus the star's noise (about 1 with ``variance`` when the model is
  right, more when the order is too low or too high for the stars);
- :func:`select_pixel_order`, the lowest order whose mean held-out ``chi2`` is
  within one standard error of the best (the one-standard-error rule, as
  :func:`ksbcore.psffield.select_order` for the moment model);
- :class:`PixelPSFModel`, one :class:`~ksbcore.epsf.PixelPSFField` per chip,
  with the star table, evaluation at galaxy positions and a table form.

The number of stars limits the order: each of the ``S^2`` frequencies of the
PSF has ``N^2 T`` unknowns (``T`` polynomial terms), and the fit wants at
least :data:`ksbcore.epsf.MIN_STARS_PER_UNKNOWN` stars per unknown: 32 stars
for a constant PSF at ``N = 4``, 96 for order 1, 192 for order 2.  Orders the
stars cannot carry are skipped (their score is NaN), never fitted to noise.
"""

import numpy as np
from astropy.table import Table, vstack

from . import arguments
from . import flags as fl
from .epsf import DEFAULT_OVERSAMPLING, MIN_STARS_PER_UNKNOWN, PixelPSFField
from .errors import DataError, FitError
from .psffield import polynomial_terms

__all__ = ["build_psf_image", "cross_validate", "select_pixel_order", "PixelPSFModel", "max_order"]


def max_order(n_stars, oversampling=DEFAULT_OVERSAMPLING):
    """Highest polynomial order ``n_stars`` can carry (-1 if not even a constant PSF)."""
    order = -1
    while n_stars >= MIN_STARS_PER_UNKNOWN * oversampling**2 * len(polynomial_terms(order + 1)):
        order += 1
    return order


def cross_validate(image, x, y, order, *, k=5, rng=0, **fit_options):
    """Held-out star residuals of a pixel PSF field of one order.

    Parameters
    ----------
    image, x, y, **fit_options
        As :meth:`ksbcore.epsf.PixelPSFField.fit` (``variance`` makes ``chi2``
        a reduced chi^2).
    order : int
        Polynomial order of the field.
    k : int
        Folds (>= 2).
    rng : int or numpy.random.Generator
        Seed of the fold assignment.

    Returns
    -------
    astropy.table.Table
        One row per star, in input order: ``x, y`` (fitted with the full
        model), ``fold`` (-1 for stars the full fit did not use), ``chi2``
        (in-sample) and ``chi2_heldout`` (NaN for unused stars).

    Raises
    ------
    FitError
        A training set is too small for the order.
    """
    if int(k) != k or k < 2:
        raise DataError(f"k={k!r}: cross-validation needs an integer number of folds >= 2")
    full = PixelPSFField.fit(image, x, y, order=order, **fit_options)
    stars = full.stars
    used = np.asarray(stars["used"], bool)
    fold = np.full(len(stars), -1)
    fold[used] = np.random.default_rng(rng).permutation(np.arange(used.sum()) % k)
    held = np.full(len(stars), np.nan)
    # the folds start from the full fit's star positions (they converge in a pass or two);
    # stars the full fit could not place keep their input positions (they are not used)
    fx = np.where(np.isfinite(stars["x"]), stars["x"], x)
    fy = np.where(np.isfinite(stars["y"]), stars["y"], y)
    for j in range(k):
        part = PixelPSFField.fit(image, fx, fy, order=order, use=used & (fold != j), positions_fitted=True,
                                 **fit_options)
        held[fold == j] = np.asarray(part.stars["chi2"])[fold == j]
    out = Table({"x": stars["x"], "y": stars["y"], "fold": fold, "chi2": stars["chi2"], "chi2_heldout": held})
    out.meta["order"] = int(order)
    return out


def select_pixel_order(image, x, y, orders=(0, 1, 2, 3), *, k=5, rng=0, **fit_options):
    """Polynomial order of the pixel PSF field by k-fold cross-validation.

    Returns
    -------
    best : int
        The lowest order whose mean held-out ``chi2`` is within one standard
        error of the lowest mean.
    scores : astropy.table.Table
        ``order, n_terms, score, score_err`` (mean held-out ``chi2`` and its
        standard error; NaN for orders the stars cannot carry).
    """
    oversampling = fit_options.get("oversampling", DEFAULT_OVERSAMPLING)
    n_usable = np.isfinite(np.asarray(x, float)).sum()
    rows = []
    for order in orders:
        row = {"order": order, "n_terms": len(polynomial_terms(order)), "score": np.nan, "score_err": np.nan}
        if order <= max_order(n_usable * (k - 1) / k, oversampling):
            try:
                cv = cross_validate(image, x, y, order, k=k, rng=rng, **fit_options)
            except FitError:
                cv = None
            if cv is not None:
                h = np.asarray(cv["chi2_heldout"], float)
                h = h[np.isfinite(h)]
                row.update(score=h.mean(), score_err=h.std(ddof=1) / np.sqrt(h.size))
        rows.append(row)
    scores = Table(rows=rows)
    s = np.asarray(scores["score"], float)
    if not np.isfinite(s).any():
        raise FitError(f"{n_usable} stars carry none of the orders {list(orders)} "
                       f"(a constant PSF needs {int(MIN_STARS_PER_UNKNOWN * oversampling**2 * k / (k - 1)) + 1} "
                       f"for {k}-fold cross-validation)")
    best_i = int(np.nanargmin(s))
    limit = s[best_i] + scores["score_err"][best_i]
    best = int(min(o for o, v in zip(scores["order"], s) if np.isfinite(v) and v <= limit))
    return best, scores


class PixelPSFModel:
    """Pixel-level PSF model of a data set: one :class:`~ksbcore.epsf.PixelPSFField` per chip.

    Attributes
    ----------
    fields : dict
        chip -> PixelPSFField.
    stars : astropy.table.Table or None
        One row per input star in input order: ``chip``, the columns of
        :attr:`ksbcore.epsf.PixelPSFField.stars` (``flags`` with
        ``STAR_REJECTED`` for the outliers, ``used``).
    scores : dict
        chip -> the cross-validation table of :func:`select_pixel_order`
        (when the order was chosen by it).
    """

    def __init__(self, fields, stars=None, scores=None):
        self.fields = {int(c): f for c, f in fields.items()}
        self.stars = stars
        self.scores = scores or {}

    @classmethod
    def fit(cls, images, stars, *, order="cv", orders=(0, 1, 2), k=5, variances=None, masks=None, gains=None,
            chip_col="chip", x_col="x", y_col="y", **fit_options):
        """Fit every chip's field.

        Parameters
        ----------
        images : dict
            chip -> (ny, nx) image.
        stars : astropy.table.Table
            Columns ``chip, x, y`` (and ``flags``: rows with flags are not used).
        order : int or "cv"
            Polynomial order of every chip, or chosen per chip by
            :func:`select_pixel_order` among ``orders`` (k folds).
        variances, masks : dict, optional
            chip -> background variance (scalar or map) / bad-pixel mask.
        gains : dict, optional
            chip -> electrons per image unit: the stars' photon noise joins
            their variance (:meth:`ksbcore.epsf.PixelPSFField.fit`'s ``gain``).
        """
        missing = [c for c in (chip_col, x_col, y_col) if c not in stars.colnames]
        if missing:
            raise DataError(f"star table lacks column(s) {', '.join(missing)}")
        chip = np.asarray(stars[chip_col])
        x = np.asarray(stars[x_col], float)
        y = np.asarray(stars[y_col], float)
        in_flags = np.asarray(stars["flags"], np.int64) if "flags" in stars.colnames else np.zeros(len(stars), int)
        fields, scores, parts, index = {}, {}, [], []
        for c in np.unique(chip):
            if int(c) not in images:
                raise DataError(f"stars on chip {c}, but no image of that chip")
            sel = np.flatnonzero(chip == c)
            ok = in_flags[sel] == 0
            xs, ys = np.where(ok, x[sel], np.nan), np.where(ok, y[sel], np.nan)
            options = dict(fit_options, variance=(variances or {}).get(int(c)), mask=(masks or {}).get(int(c)),
                           gain=(gains or {}).get(int(c)))
            chosen = order
            if order == "cv":
                chosen, scores[int(c)] = select_pixel_order(images[int(c)], xs, ys, orders, k=k, **options)
            field = PixelPSFField.fit(images[int(c)], xs, ys, order=chosen, **options)
            fields[int(c)] = field
            part = field.stars.copy()
            part["flags"] = np.where(ok, part["flags"], in_flags[sel])
            part["x_input"], part["y_input"] = x[sel], y[sel]
            part.add_column(np.full(len(sel), int(c)), name="chip", index=0)
            parts.append(part)
            index.append(sel)
        table = vstack(parts)[np.argsort(np.concatenate(index), kind="stable")]
        return cls(fields, table, scores)

    def evaluate(self, chip, x, y):
        """PSF images at chip positions: (n, M, M) unit-sum arrays (all chips share ``N`` and ``S``),
        and flags (``PSF_INVALID`` where the chip has no model; the image is NaN there)."""
        x = np.atleast_1d(np.asarray(x, float))
        y = np.atleast_1d(np.asarray(y, float))
        chip = np.broadcast_to(np.asarray(chip), x.shape)
        some = next(iter(self.fields.values()))
        M = some.oversampling * some.size
        out = np.full((x.size, M, M), np.nan)
        flags = np.full(x.size, fl.PSF_INVALID, dtype=np.int64)
        for c, field in self.fields.items():
            ny, nx = field.shape
            sel = np.flatnonzero((chip == c) & np.isfinite(x) & np.isfinite(y) & (x >= -0.5) & (x <= nx - 0.5)
                                 & (y >= -0.5) & (y <= ny - 0.5))
            if sel.size:
                out[sel] = field.evaluate(x[sel], y[sel])
                flags[sel] = 0
        return out, flags

    def to_table(self):
        """All chips' term images in one table: ``chip, p, q, image``; meta per chip."""
        parts = []
        for c, field in sorted(self.fields.items()):
            t = field.to_table()
            t.add_column(np.full(len(t), c), name="chip", index=0)
            parts.append(t)
        table = vstack(parts, metadata_conflicts="silent")
        table.meta = {"model": "PixelPSFModel",
                      "chips": {c: {k: f.to_table().meta[k] for k in ("order", "oversampling", "size", "shape",
                                                                       "band_limit")}
                                for c, f in self.fields.items()}}
        return table

    @classmethod
    def from_table(cls, table):
        """Rebuild (without stars) from :meth:`to_table` output."""
        try:
            chips = table.meta["chips"]
        except KeyError:
            raise DataError("pixel PSF table lacks its per-chip meta; was it written by PixelPSFModel.to_table?") \
                from None
        fields = {}
        for c, meta in chips.items():
            sub = table[np.asarray(table["chip"]) == int(c)]
            sub.meta = dict(meta)
            fields[int(c)] = PixelPSFField.from_table(sub)
        return cls(fields)


def build_psf_image(image, x, y, *, oversampling=DEFAULT_OVERSAMPLING, size=None, variance=None, mask=None,
                    return_stars=False, **fit_options):
    """Oversampled effective PSF from stars at arbitrary sub-pixel positions on one image.

    Parameters
    ----------
    image : (ny, nx) array_like
        Background-subtracted image, ``image[y, x]`` (:mod:`ksbcore.conventions`);
        a masked array's mask joins ``mask`` (:mod:`ksbcore.arguments`).
    x, y : (K,) array_like
        Star positions, 0-based pixels; refined by the fit (errors of a few
        tenths of a pixel are fine).  A Quantity in ``u.pix`` is converted,
        another unit refused; ``x`` and ``y`` must have one length.
    oversampling : int
        ``N``, PSF samples per pixel (default 4: the WF optics need > 2.8).
    size : int, optional
        Stamp side ``S``, pixels (default :data:`DEFAULT_SIZE`).
    variance : float or (ny, nx) array_like, optional
        Pixel noise variance: stars are weighted by it.
    mask : (ny, nx) array_like of bool, optional
        True at bad pixels.
    **fit_options
        Passed to :meth:`PixelPSFField.fit` (``clip_sigma``, ``band_limit``, ``n_iter``).
    return_stars : bool
        Also return the star table (:attr:`PixelPSFField.stars`: fitted
        positions, fluxes, ``chi2``, ``used`` and ``flags``, one row per
        input star in order).

    Returns
    -------
    psf : (N S, N S) ndarray
        Samples of the effective PSF at ``(n - N S//2) / N`` px from its
        centre (index ``[N S//2, N S//2]``, where its Gaussian-weighted
        centroid with ``omega = 2`` px is), normalised to unit sum: a star of
        flux ``F`` at ``x_k`` puts ``F N^2 psf[c + N (m - x_k)]`` into pixel
        ``m`` (the array is the PSF per unit area divided by ``N^2``).  The
        input :func:`ksbcore.measure_deconvolved` takes.
    stars : astropy.table.Table
        Only with ``return_stars``.

    Raises
    ------
    DataError, FitError
        See :meth:`PixelPSFField.fit` (e.g. fewer than ``2 N^2`` usable stars).

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(1)
    >>> yy, xx = np.mgrid[:300, :300]
    >>> gx, gy = np.meshgrid(np.arange(25, 280, 30), np.arange(25, 280, 30))
    >>> xs, ys = gx.ravel() + rng.uniform(-0.5, 0.5, 81), gy.ravel() + rng.uniform(-0.5, 0.5, 81)
    >>> img = sum(np.exp(-((xx - a) ** 2 + (yy - b) ** 2) / (2 * 1.2**2)) for a, b in zip(xs, ys))
    >>> psf = build_psf_image(img, xs + 0.1, ys - 0.1, size=16)
    >>> print(psf.shape, round(float(psf.sum()), 12), [int(i) for i in np.unravel_index(psf.argmax(), psf.shape)])
    (64, 64) 1.0 [32, 32]
    """
    # the public boundary (ksbcore.arguments): masked arrays, pixel Quantities, exact lengths
    image, mask, variance = arguments.image_inputs(image, mask, variance)
    x, y = arguments.pixels(x, "x"), arguments.pixels(y, "y")
    arguments.matching_lengths(x=x, y=y)
    model = PixelPSFField.fit(image, x, y, order=0, oversampling=oversampling, size=size, variance=variance,
                              mask=mask, **fit_options)
    ny, nx = model.shape
    psf = model.evaluate([(nx - 1) / 2], [(ny - 1) / 2])[0]
    return (psf, model.stars) if return_stars else psf
