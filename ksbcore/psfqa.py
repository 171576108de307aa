"""Pixel-level QA of a PSF-field model: star, model and residual images.

For a star at ``(x, y)`` the model PSF is rendered on the star's pixels at
its sub-pixel position and flux, both fitted to the stamp by least squares
with the PSF's shape fixed (Gauss-Newton on flux and position: Piff's
"reflux"), so that star minus model shows the model's error of *shape*:

* the pixel model (:class:`ksbcore.exact_method.PixelField`): its oversampled
  effective PSF at the star, shifted to the star's sub-pixel phase by
  band-limited (Fourier) interpolation of its samples and sampled at the
  pixel centres (:func:`render_effective`; the effective PSF includes the
  pixel, so nothing is integrated);
* any other model of ``p11, p12, p22`` (the moment polynomial): an
  elliptical Gaussian with the model's unweighted second moments, with the
  camera distortion put back (``P' = P + phi P + P phi^T``, the inverse of
  :func:`ksbcore.psf.correct_psf_distortion` to first order), sampled at
  the pixel centres (:func:`render_gaussian`).  It is what the moment
  chain assumes the PSF is, not an image the model claims: its residuals
  show the WFPC2 wings the Gaussian assumption misses.

:func:`psf_stamps` gives the images of chosen stars; :func:`mean_residuals`
the mean normalised residual ``(star - model) / flux`` of each chip.  On a
data set (:class:`ksbcore.pipeline.Pipeline`) both PSF-field models side by
side: :func:`model_rho` (rho1-rho5, :mod:`ksbcore.rho`), :func:`star_stamps`
and :func:`chip_residuals`.
Conventions: :mod:`ksbcore.conventions` (``image[y, x]``, 0-based pixels).
"""

import dataclasses

import numpy as np
from astropy.table import Table, vstack

from . import flags as fl
from .errors import DataError
from .measure import sky_and_noise
from .pointing import camera_phi
from .rho import DEFAULT_BINS, rho_statistics
from .vocabulary import MOMENT_METHODS, Method

__all__ = ["render_gaussian", "render_effective", "psf_stamps", "mean_residuals", "model_label",
           "STAMP_HALF", "MODELS", "model_params", "model_rho", "star_stamps", "chip_residuals"]

#: Stamps are ``2 STAMP_HALF + 1`` pixels on a side (2.1" on the WF chips).
STAMP_HALF = 10
_N_STEPS = 4  # Gauss-Newton steps of flux and position
_MAX_STEP = 0.5  # pixels per step


def model_label(model):
    """What the rendered model image is, for captions."""
    if hasattr(model, "field"):
        return "pixel model: its effective PSF at the star's sub-pixel position"
    return "moment model: an elliptical Gaussian with the model's unweighted moments p11, p12, p22"


def render_gaussian(cov, dx, dy, half=STAMP_HALF):
    """Unit-flux elliptical Gaussians sampled at pixel centres, and their position derivatives.

    Parameters
    ----------
    cov : (K, 2, 2) array
        Covariances (pixels^2): ``[[p11, p12], [p12, p22]]``.
    dx, dy : (K,) array
        Centre of each Gaussian relative to the stamp's central pixel, pixels.
    half : int
        Stamps are ``2 half + 1`` pixels on a side.

    Returns
    -------
    model, d_dx, d_dy : (K, 2 half + 1, 2 half + 1) arrays
        ``G(m - c)`` at pixel offsets ``m`` and its derivatives in the centre
        ``c`` (NaN where ``cov`` is not positive definite).
    """
    cov = np.asarray(cov, float)
    offs = np.arange(-half, half + 1, dtype=float)
    ux = offs[None, None, :] - np.asarray(dx, float)[:, None, None]
    uy = offs[None, :, None] - np.asarray(dy, float)[:, None, None]
    det = cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        det = np.where(det > 0, det, np.nan)
        ixx, iyy, ixy = cov[:, 1, 1] / det, cov[:, 0, 0] / det, -cov[:, 0, 1] / det
        ixx, iyy, ixy = ixx[:, None, None], iyy[:, None, None], ixy[:, None, None]
        q = ixx * ux**2 + 2 * ixy * ux * uy + iyy * uy**2
        g = np.exp(-0.5 * q) / (2 * np.pi * np.sqrt(det))[:, None, None]
    return g, g * (ixx * ux + ixy * uy), g * (ixy * ux + iyy * uy)


def render_effective(images, oversampling, dx, dy, half=STAMP_HALF):
    """Effective PSFs sampled at pixel centres for a source at a sub-pixel position.

    Parameters
    ----------
    images : (M, M) or (K, M, M) array
        Effective PSF(s), samples at ``(n - M//2) / N`` px from the centre,
        unit sum (:meth:`ksbcore.epsf.PixelPSFField.evaluate`): one for all
        sources, or one each.
    oversampling : int
        ``N``.
    dx, dy : (K,) array
        Source position relative to the stamp's central pixel, pixels.
    half : int
        Stamps are ``2 half + 1`` pixels on a side.

    Returns
    -------
    model, d_dx, d_dy : (K, 2 half + 1, 2 half + 1) arrays
        ``N^2 P(m - c)`` (the flux a unit source at ``c`` puts into pixel
        ``m``, :func:`ksbcore.build_psf_image`) by band-limited interpolation
        of the samples, and its derivatives in ``c``; zero beyond the
        samples' span (``M / 2N`` px from the source along x or y).
    """
    images = np.asarray(images, float)
    N = int(oversampling)
    M = images.shape[-1]
    spectra = np.fft.fft2(np.fft.ifftshift(images, axes=(-2, -1)))
    nu = np.fft.fftfreq(M, d=1.0 / N)  # cycles/px
    offs = np.arange(-half, half + 1, dtype=float)
    ux = offs[None, :] - np.atleast_1d(np.asarray(dx, float))[:, None]  # (K, S)
    uy = offs[None, :] - np.atleast_1d(np.asarray(dy, float))[:, None]
    ex = np.exp(2j * np.pi * ux[:, :, None] * nu[None, None, :])  # (K, S, M)
    ey = np.exp(2j * np.pi * uy[:, :, None] * nu[None, None, :])
    deriv = -2j * np.pi * nu  # d/dc of exp(2 pi i nu (m - c))
    K, S = ux.shape
    if spectra.ndim == 2:  # one PSF: a single (K S, M) x (M, M) product
        rows = (ey.reshape(K * S, M) @ spectra).reshape(K, S, M)
        rows_dy = ((ey * deriv).reshape(K * S, M) @ spectra).reshape(K, S, M)
    else:
        rows = np.einsum("kaq,kqp->kap", ey, spectra, optimize=True)
        rows_dy = np.einsum("kaq,kqp->kap", ey * deriv, spectra, optimize=True)
    scale = N * N / M**2
    # the samples span |u| < M / 2N px and their interpolant is periodic: no light beyond
    inside = (np.abs(uy) < M / (2 * N))[:, :, None] & (np.abs(ux) < M / (2 * N))[:, None, :]
    model = np.where(inside, np.einsum("kap,kbp->kab", rows, ex).real * scale, 0.0)
    d_dx = np.where(inside, np.einsum("kap,kbp->kab", rows, ex * deriv).real * scale, 0.0)
    d_dy = np.where(inside, np.einsum("kap,kbp->kab", rows_dy, ex).real * scale, 0.0)
    return model, d_dx, d_dy


def _cut(image, x, y, half):
    """Stamps about the nearest pixels (NaN off the image) and the star's offset from them."""
    ny, nx = image.shape
    bx, by = np.floor(x + 0.5).astype(int), np.floor(y + 0.5).astype(int)
    offs = np.arange(-half, half + 1)
    xs, ys = bx[:, None] + offs, by[:, None] + offs
    inside = (xs[:, None, :] >= 0) & (xs[:, None, :] < nx) & (ys[:, :, None] >= 0) & (ys[:, :, None] < ny)
    stamps = image[np.clip(ys, 0, ny - 1)[:, :, None], np.clip(xs, 0, nx - 1)[:, None, :]].astype(float)
    return np.where(inside, stamps, np.nan), bx, by


def _fit(stamps, render, dx, dy, weight):
    """Flux and position of each star by Gauss-Newton with the PSF's shape fixed."""
    good = np.isfinite(stamps) & (weight > 0)
    data = np.where(good, stamps, 0.0)
    w = np.where(good, weight, 0.0)
    model, _, _ = render(dx, dy)
    flux = np.sum(w * data * model, (1, 2)) / np.sum(w * model**2, (1, 2))
    for _ in range(_N_STEPS):
        model, mx, my = render(dx, dy)
        # residual r = data - F model(c); d(F model)/dF = model, /dc = F dmodel/dc
        D = np.stack([model, flux[:, None, None] * mx, flux[:, None, None] * my], 1)
        r = data - flux[:, None, None] * model
        A = np.einsum("kpij,kqij->kpq", D * w[:, None], D)
        b = np.einsum("kpij,kij->kp", D * w[:, None], r)
        with np.errstate(invalid="ignore"):
            ok = np.all(np.isfinite(A), (1, 2)) & (np.abs(np.linalg.det(np.where(np.isfinite(A), A, 0.0))) > 0)
        step = np.zeros_like(b)
        if ok.any():
            step[ok] = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
        flux = flux + step[:, 0]
        dx = dx + np.clip(step[:, 1], -_MAX_STEP, _MAX_STEP)
        dy = dy + np.clip(step[:, 2], -_MAX_STEP, _MAX_STEP)
    model, _, _ = render(dx, dy)
    return flux, dx, dy, flux[:, None, None] * model, good


def _renderer(model, chip, x, y, phi, half):
    """``render(dx, dy)`` for the stars of one chip, and the stars it cannot render."""
    field = model.field(chip) if hasattr(model, "field") else None
    if hasattr(model, "field"):
        if field is None:
            return None, np.ones(x.size, bool)
        ny, nx = field.shape
        off = ~((x >= -0.5) & (x <= nx - 0.5) & (y >= -0.5) & (y <= ny - 0.5))
        if field.order == 0:  # one PSF for the chip
            images = field.evaluate([(nx - 1) / 2], [(ny - 1) / 2])[0]
        else:
            images = np.zeros((x.size, field.oversampling * field.size, field.oversampling * field.size))
            if (~off).any():
                images[~off] = field.evaluate(x[~off], y[~off])
        return (lambda dx, dy: render_effective(images, field.oversampling, dx, dy, half)), off
    psf = model.evaluate(chip, x, y)
    cov = np.stack([np.stack([psf["p11"], psf["p12"]], -1), np.stack([psf["p12"], psf["p22"]], -1)], -2)
    cov = np.asarray(cov, float)
    if phi is not None:  # the model is free of the camera distortion: put it back
        phi = np.broadcast_to(np.asarray(phi, float), cov.shape)
        cov = cov + phi @ cov + cov @ np.swapaxes(phi, -1, -2)
    bad = (np.asarray(psf["flags"]) & fl.PSF_INVALID) != 0
    cov[bad] = np.nan
    return (lambda dx, dy: render_gaussian(cov, dx, dy, half)), bad


def psf_stamps(model, image, chip, x, y, *, variance=None, phi=None, half=STAMP_HALF):
    """Star, model and residual images of stars on one chip.

    Parameters
    ----------
    model : ksbcore.psfmodel.PSFField
        The pixel model (rendered from its effective PSF) or a model of
        ``p11, p12, p22`` (rendered as an elliptical Gaussian; module docstring).
    image : (ny, nx) array
        The chip's image, sky subtracted (``image[y, x]``).
    chip : int
        The chip.
    x, y : (K,) array_like
        Star positions (0-based pixels): starting values of the fit.
    variance : float or (ny, nx) array, optional
        Pixel noise variance: the fit's weights and ``chi2``.
    phi : (K, 2, 2) or (2, 2) array, optional
        Camera distortion at the stars (eq:phi_def), put back into a moment
        model's PSF (the pixel model already holds it).
    half : int
        Stamps are ``2 half + 1`` pixels on a side, centred on the star's
        nearest pixel.

    Returns
    -------
    astropy.table.Table
        One row per star in input order: ``x, y`` (fitted, pixels),
        ``flux`` (fitted, image units), ``star, model, residual`` (stamps,
        image units; NaN off the chip), ``chi2`` (sum of squared residuals
        over ``variance``, per degree of freedom; NaN without ``variance``),
        ``rms_residual`` (rms of ``residual / flux`` over the stamp), and
        ``flags`` (``PSF_INVALID`` where the model cannot be rendered,
        ``EDGE`` where the stamp leaves the chip); ``meta["model"]`` says
        what the model image is.
    """
    image = np.asarray(image, float)
    if image.ndim != 2:
        raise DataError(f"image must be 2-d, got shape {image.shape}")
    x = np.atleast_1d(np.asarray(x, float))
    y = np.atleast_1d(np.asarray(y, float))
    if x.shape != y.shape:
        raise DataError(f"x and y must have one length, got {x.size} and {y.size}")
    K, S = x.size, 2 * half + 1
    flags = np.zeros(K, np.int64)
    finite = np.isfinite(x) & np.isfinite(y)
    flags[~finite] |= fl.NONFINITE
    xs, ys = np.where(finite, x, 0.0), np.where(finite, y, 0.0)
    stamps, bx, by = _cut(image, xs, ys, half)
    flags[finite & ~np.isfinite(stamps).all((1, 2))] |= fl.EDGE
    if variance is None:
        weight = np.ones_like(stamps)
    elif np.ndim(variance) == 0:
        weight = np.full_like(stamps, 1.0 / float(variance))
    else:
        var_stamps, _, _ = _cut(np.asarray(variance, float), xs, ys, half)
        with np.errstate(divide="ignore", invalid="ignore"):
            weight = np.where(var_stamps > 0, 1.0 / var_stamps, 0.0)
    render, bad = _renderer(model, chip, xs, ys, phi, half)
    flags[bad] |= fl.PSF_INVALID
    live = finite & ~bad
    out = {name: np.full(K, np.nan) for name in ("x", "y", "flux", "chi2", "rms_residual")}
    model_img = np.full((K, S, S), np.nan)
    if render is not None and live.any():
        rows = np.flatnonzero(live)

        def sub(dx, dy):  # the renderer takes every star of the chip: fill the others in
            fx, fy = np.zeros(K), np.zeros(K)
            fx[rows], fy[rows] = dx, dy
            return tuple(part[rows] for part in render(fx, fy))
        flux, dx, dy, fitted, good = _fit(stamps[rows], sub, xs[rows] - bx[rows], ys[rows] - by[rows],
                                          weight[rows])
        model_img[rows] = np.where(np.isfinite(stamps[rows]), fitted, np.nan)
        out["x"][rows], out["y"][rows], out["flux"][rows] = bx[rows] + dx, by[rows] + dy, flux
        resid = stamps[rows] - fitted
        if variance is not None:
            dof = np.maximum(good.sum((1, 2)) - 3, 1)
            out["chi2"][rows] = np.nansum(np.where(good, resid**2 * weight[rows], 0.0), (1, 2)) / dof
        with np.errstate(invalid="ignore", divide="ignore"):
            out["rms_residual"][rows] = np.sqrt(np.nanmean((resid / flux[:, None, None]) ** 2, (1, 2)))
    table = Table({"x": out["x"], "y": out["y"], "flux": out["flux"], "star": stamps, "model": model_img,
                   "residual": stamps - model_img, "chi2": out["chi2"], "rms_residual": out["rms_residual"],
                   "flags": flags})
    table.meta["model"] = model_label(model)
    return table


def mean_residuals(model, images, stars, *, variances=None, phis=None, half=STAMP_HALF):
    """Mean normalised residual image ``(star - model) / flux`` of each chip.

    Parameters
    ----------
    model : ksbcore.psfmodel.PSFField
    images : dict
        chip -> sky-subtracted image.
    stars : astropy.table.Table
        ``chip, x, y`` of the stars to average (e.g. those the fit used).
    variances, phis : dict, optional
        chip -> as :func:`psf_stamps` ``variance`` / per-star ``phi`` (rows
        of ``stars`` on that chip, in order).
    half : int
        Stamp half-size, pixels.

    Returns
    -------
    astropy.table.Table
        One row per chip with stars: ``chip``, ``n`` (stars averaged: no flag,
        stamp on the chip), ``residual`` (mean normalised residual stamp,
        dimensionless per pixel), ``rms`` (its rms over the stamp),
        ``median_chi2``; ``meta["model"]``.
    """
    chips = np.asarray(stars["chip"], int)
    rows = []
    for c in sorted(set(chips.tolist())):
        if c not in images:
            raise DataError(f"stars on chip {c}, but no image of that chip")
        on = chips == c
        st = psf_stamps(model, images[c], c, np.asarray(stars["x"], float)[on], np.asarray(stars["y"], float)[on],
                        variance=(variances or {}).get(c), phi=(phis or {}).get(c), half=half)
        ok = (np.asarray(st["flags"]) == 0) & np.isfinite(st["flux"]) & (np.asarray(st["flux"]) > 0)
        if ok.any():
            mean = np.mean(np.asarray(st["residual"])[ok] / np.asarray(st["flux"])[ok, None, None], axis=0)
        else:
            mean = np.full((2 * half + 1,) * 2, np.nan)
        chi2 = np.asarray(st["chi2"])[ok]
        rows.append({"chip": c, "n": int(ok.sum()), "residual": mean, "rms": float(np.sqrt(np.mean(mean**2))),
                     "median_chi2": float(np.median(chi2)) if chi2.size and np.isfinite(chi2).any() else np.nan})
    if not rows:
        raise DataError("no stars to average")
    table = Table(rows=rows)
    table.meta["model"] = model_label(model)
    return table


# -- on a data set: the pipeline's two PSF-field models side by side ----------------------

#: The PSF-field models the QA compares: the moment polynomial and the pixel model.
MODELS = ("moment", "pixel")


def model_params(params, which):
    """``params`` with the method that fits the PSF model ``which`` ("moment": the
    polynomial of the chosen moment method, or of the improved chain when the
    method is ``exact``; "pixel": the ``exact`` method's pixel model)."""
    if which not in MODELS:
        raise DataError(f"PSF model {which!r}: must be one of {', '.join(MODELS)}")
    if which == "pixel":
        return dataclasses.replace(params, method=Method.EXACT.value)
    if params.method in MOMENT_METHODS:
        return params
    return dataclasses.replace(params, method=Method.IMPROVED.value)


def _stars_with_fields(pipeline, params):
    """The model's fit-input stars (one row per PSF star) with their star field."""
    params = pipeline.resolve(params)
    model = pipeline.fitted_psf(params)
    stars = model.stars.copy(copy_data=False)
    stars["field"] = pipeline.psf_stars(params)["field"]
    return model, stars


def model_rho(pipeline, params, *, bins=DEFAULT_BINS, errors="shot", models=MODELS):
    """rho1 ... rho5 (:func:`ksbcore.rho.rho_statistics`) of the PSF-field models.

    Pairs within one star field and chip; cached in the pipeline.

    Parameters
    ----------
    models : sequence of {"moment", "pixel"}
        The models, in the table's order (the pixel model is the costly one to fit).

    Returns
    -------
    astropy.table.Table
        The rows of :func:`~ksbcore.rho.rho_statistics` for each model, with a
        first column ``model`` ("moment", "pixel").
    """
    parts = {which: pipeline.resolve(model_params(params, which)) for which in models}
    if not parts:
        raise DataError("no PSF model asked for")
    key = (tuple(parts), tuple(p.key("psf_model") for p in parts.values()), tuple(bins), errors)

    def make():
        tables = []
        for which, p in parts.items():
            model, stars = _stars_with_fields(pipeline, p)
            groups = np.char.add(np.char.add(np.asarray(stars["field"]).astype(str), "/"),
                                 np.asarray(stars["chip"]).astype(str))
            table = rho_statistics(model, groups=groups, bins=bins, errors=errors)
            table.add_column(np.full(len(table), which), name="model", index=0)
            tables.append(table)
        out = vstack(tables, metadata_conflicts="silent")
        out.meta["n_stars"] = {w: t.meta["n_stars"] for w, t in zip(parts, tables)}
        return out
    return pipeline.derived("model_rho", key, make)


def _chip_image(pipeline, field, chip):
    image = np.asarray(getattr(pipeline.field_images(field)[chip], "data", pipeline.field_images(field)[chip]),
                       float)
    sky, sigma = sky_and_noise(image)
    return image - sky, sigma**2


def star_stamps(pipeline, params, field, rows, which, *, half=STAMP_HALF):
    """Star, model and residual images (:func:`psf_stamps`) of stars of a star field.

    Parameters
    ----------
    pipeline : ksbcore.pipeline.Pipeline
    params : ksbcore.params.Params
    field : str
        Star field name.
    rows : sequence of int
        Rows of the field's star table (catalogue order, as
        :attr:`ksbcore.products.Result.stars`).
    which : {"moment", "pixel"}
        The PSF-field model.

    Returns
    -------
    astropy.table.Table
        As :func:`psf_stamps`, with ``row`` and ``chip`` first; after each
        chip's sky, variance its noise estimate (:func:`ksbcore.measure.sky_and_noise`).
    """
    p = pipeline.resolve(model_params(params, which))
    model = pipeline.fitted_psf(p)
    stars = pipeline.star_moments(field, p.omega_star)
    rows = np.asarray(list(rows), int)
    if rows.size and (rows.min() < 0 or rows.max() >= len(stars)):
        raise DataError(f"star field {field!r} has {len(stars)} stars; rows {rows.min()}..{rows.max()} asked")
    chip = np.asarray(stars["chip"], int)[rows]
    parts, order = [], []
    for c in sorted(set(chip.tolist())):
        on = rows[chip == c]
        image, variance = _chip_image(pipeline, field, c)
        x, y = np.asarray(stars["x"], float)[on], np.asarray(stars["y"], float)[on]
        phi = None if which == "pixel" else camera_phi(np.full(on.size, c), x, y, p.distortion,
                                                         pipeline.instrument)
        table = psf_stamps(model, image, c, x, y, variance=variance, phi=phi, half=half)
        table.add_column(on, name="row", index=0)
        table.add_column(np.full(on.size, c), name="chip", index=1)
        parts.append(table)
        order.append(np.flatnonzero(chip == c))
    if not parts:
        empty = psf_stamps(model, np.zeros((1, 1)), 0, [], [], half=half)
        empty.add_column(np.zeros(0, int), name="row", index=0)
        empty.add_column(np.zeros(0, int), name="chip", index=1)
        return empty
    out = vstack(parts, metadata_conflicts="silent")[np.argsort(np.concatenate(order), kind="stable")]
    out.meta["model"] = model_label(model)
    return out


def chip_residuals(pipeline, params, which, *, half=STAMP_HALF):
    """Mean normalised residual image of each chip (:func:`mean_residuals`) over the
    stars the model ``which`` was fitted to, every star field together; cached.

    Returns
    -------
    astropy.table.Table
        ``chip, n, residual, rms, median_chi2`` (``n``-weighted over the star fields).
    """
    p = pipeline.resolve(model_params(params, which))

    def make():
        model, stars = _stars_with_fields(pipeline, p)
        used = stars[np.asarray(stars["used"], bool)]
        pieces = []
        for field in sorted(set(np.asarray(used["field"]).astype(str).tolist())):
            sub = used[np.asarray(used["field"]).astype(str) == field]
            images, variances, phis = {}, {}, {}
            for c in sorted(set(np.asarray(sub["chip"], int).tolist())):
                images[c], variances[c] = _chip_image(pipeline, field, c)
                on = np.asarray(sub["chip"], int) == c
                if which != "pixel":
                    phis[c] = camera_phi(np.full(on.sum(), c), np.asarray(sub["x"], float)[on],
                                         np.asarray(sub["y"], float)[on], p.distortion, pipeline.instrument)
            pieces.append(mean_residuals(model, images, sub, variances=variances,
                                         phis={c: v for c, v in phis.items() if v is not None}, half=half))
        rows = []
        for c in sorted({int(c) for t in pieces for c in t["chip"]}):
            hits = [t[np.asarray(t["chip"]) == c][0] for t in pieces if c in np.asarray(t["chip"])]
            n = np.array([h["n"] for h in hits], float)
            if n.sum() == 0:
                mean = np.full((2 * half + 1,) * 2, np.nan)
            else:
                mean = sum(w * np.nan_to_num(np.asarray(h["residual"])) for w, h in zip(n, hits)) / n.sum()
            chi2 = np.array([h["median_chi2"] for h in hits], float)
            rows.append({"chip": c, "n": int(n.sum()), "residual": mean, "rms": float(np.sqrt(np.mean(mean**2))),
                         "median_chi2": float(np.nansum(chi2 * n) / n.sum()) if n.sum() else np.nan})
        table = Table(rows=rows)
        table.meta["model"] = model_label(model)
        return table
    return pipeline.derived("chip_residuals", (p.key("psf_model"), which, half), make)
