"""Oversampled effective PSF from stars at random sub-pixel positions, varying across a chip.

Why
    WFPC2 star images are undersampled (the optical core is ~1 px), so one star
    does not show the PSF; many stars at different sub-pixel phases do.  The
    *effective* PSF (Anderson & King 2000, PASP 112, 1360) is the optical PSF
    convolved with the pixel response (and charge diffusion, and the camera's
    local map: everything a star goes through), so that a star of flux ``F`` at
    ``x_k`` puts ``F P(m - x_k)`` into pixel ``m``: no integral over the pixel is
    left to do.  :mod:`ksbcore.deconvolve` needs ``P`` finer than the pixels.

What (a linear least-squares fit in Fourier space, exact for band-limited PSFs)
    ``P`` is represented by its samples at ``1/N`` px (``N`` = oversampling) on
    an ``M = N S`` grid (``S`` the stamp side, pixels), i.e. by the discrete
    Fourier coefficients ``P^[q]`` at frequencies ``nu_q = q/S`` cycles/px,
    ``|nu| < N/2``, and between samples by band-limited interpolation (exact
    when the PSF has no power beyond ``N/2`` cycles/px: the WF optics cut off at
    1.4 cycles/px at 800 nm, so ``N = 4`` samples it fully, ``N = 3`` nearly).
    The coarse DFT of a star stamp (pixel offsets ``m`` about ``b_k``, the
    pixel nearest the star, ``delta_k = x_k - b_k``) is then

    .. math::
        \\hat s_k[j] = \\frac{F_k}{N^2} \\sum_{a} \\hat P[j + a S]\\,
                      e^{-2\\pi i (j/S + a) \\cdot \\delta_k},
        \\qquad a \\in \\{-N/2, \\dots, N/2 - 1\\}^2,

    because a sum over the pixels of ``e^{2 pi i nu m}`` keeps only the aliases
    ``nu = j/S + a`` of each coarse frequency ``j``.  With the phase
    ``e^{-2 pi i j . delta_k / S}`` moved to the data, every coarse frequency is
    an independent linear problem for its ``N^2`` aliases, with one design
    matrix ``Phi[k, a] = F_k exp(-2 pi i a . delta_k)`` shared by all ``S^2``
    frequencies: the whole fit is one small least-squares solve with ``S^2``
    right-hand sides.  Stars at a regular grid of phases make ``Phi`` a
    Fourier matrix (the interlacing of :func:`ksbcore.deconvolve.interlace_stars`);
    stars at random phases need ``K >~ 2 N^2`` of them for a well-conditioned
    ``Phi``.  A PSF varying across the chip is ``P^(x) = sum_t c_t L_t(x)``
    with the Legendre products ``L_t`` of :mod:`ksbcore.psffield`: the design
    grows to ``Phi[k, (a, t)] = F_k e^{-2 pi i a . delta_k} L_t(x_k)``, still
    shared by all frequencies, so ``K >~ 2 N^2 T`` stars for ``T`` terms.
    Fluxes and positions of the stars are fitted in turn (Gauss-Newton on the
    same Fourier residuals: Parseval makes them the pixel residuals), and the
    degeneracy between a shift of every star and of the PSF is fixed by
    putting the PSF's Gaussian-weighted centroid (eq:centroid, ``omega = 2``
    px, the paper's stellar weight) on the array centre.

    This is the effective-PSF method of photutils' ``EPSFBuilder`` and of
    Piff's ``PixelGrid`` (which interpolate the PSF's samples in real space and
    fit by iterated residual averaging, or a large sparse least squares): in
    Fourier space the interpolation is exact for a band-limited PSF, and the
    least squares splits into ``S^2`` problems of ``N^2 T`` unknowns.  No
    library fits it: photutils' builder has no spatial variation and its
    residual-averaging converges slowly at random phases; Piff is a whole
    pipeline (its own I/O, WCS and config) for one function.

Assumptions and limits
    The stamps are background-subtracted (a constant per star cannot be told
    from the PSF's lowest frequency), isolated (neighbours are the star
    selection's job), and the stamp side ``S`` holds the PSF: light beyond
    ``S/2`` px is lost, and the model is periodic over ``S``.  Pixel noise is
    taken as uniform within a stamp (the mean of ``variance`` there).

Conventions: :mod:`ksbcore.conventions` (0-based pixels, ``(x, y)`` order,
``image[y, x]``).  Flags: :mod:`ksbcore.flags`.
"""

import numpy as np
from astropy.table import Table

from . import flags as fl
from .errors import DataError, FitError
from .moments import _as_image, _as_mask, _as_positions, _as_variance, measure_moments
from .epsf_stamps import CENTROID_OMEGA, _cut, _weighted_centroid
from .psffield import _design, polynomial_terms

__all__ = ["PixelPSFField", "DEFAULT_OVERSAMPLING", "DEFAULT_SIZE", "CENTROID_OMEGA",
           "MIN_STARS_PER_UNKNOWN"]

DEFAULT_OVERSAMPLING = 4
#: Default stamp side, pixels (3.2" on the WF chips: the core, the first
#: rings and the brightest part of the spikes).
DEFAULT_SIZE = 32
#: Usable stars needed per unknown of each frequency (``N^2 T``): below it the
#: fit follows the noise of individual stars.
MIN_STARS_PER_UNKNOWN = 2.0
#: Robust standard deviations of the per-star reduced chi^2 beyond which a
#: star is rejected (a cosmic ray, a neighbour, a galaxy).
CLIP_SIGMA = 5.0
#: Gauss-Newton steps of the star positions (at most; the fit stops when they converge).
_N_ITER = 6
#: Rounds of outlier rejection at most (each re-solves the PSF without moving the stars;
#: a cap, because a star near the threshold can flip in and out).
_MAX_CLIP_ROUNDS = 8
#: Star positions have converged when no Gauss-Newton step exceeds this, pixels.
_POSITION_TOL = 1e-4
#: Band limit of the PSF model, cycles/px along each axis.  Undersampled stars
#: do not fix the PSF alone: shifting every star by a smooth function ``e`` of
#: its sub-pixel phase and warping the PSF to ``P(u - e(u mod 1))`` leaves
#: every pixel unchanged -- if the warped PSF can be represented.  The warp
#: moves power by integer frequencies, so a model limited to ``|nu| <= 1.5``
#: cannot hold it for a PSF with power between 0.5 and 1.5 cycles/px, and the
#: fit is unique; the WF optics cut off at D/lambda = 1.45 cycles/px at 800 nm
#: (1.9 at 600 nm: raise the oversampling so that ``N/2 - 1`` clears it).
DEFAULT_BAND_LIMIT = 1.5
_MAD_TO_SIGMA = 1.4826


def _alias_indices(N, S):
    """Fine frequency index ``(j + a S) mod M`` as an (N, S) array, and ``nu = j/S + a`` (cycles/px)."""
    a = np.arange(-(N // 2), N - N // 2)[:, None]
    j = np.arange(S)[None, :]
    return (j + a * S) % (N * S), j / S + a


class PixelPSFField:
    """Oversampled effective PSF whose pixel values are polynomials in chip position.

    ``P(x; u) = sum_t L_t(x) A_t(u)``: ``A_t`` (``T`` images of ``M x M``
    samples at ``1/N`` px, centre index ``[M//2, M//2]``) and ``L_t`` the
    Legendre products of :func:`ksbcore.psffield.polynomial_terms` in chip
    coordinates scaled to [-1, 1].  Build it with :meth:`fit` (or
    :meth:`from_table`); :meth:`evaluate` gives the PSF images at positions.

    Attributes
    ----------
    terms_images : (T, M, M) ndarray
        ``A_t``, in units of the unit-sum PSF.
    order, oversampling, size, shape : int, int, int, (int, int)
        Polynomial order, ``N``, stamp side ``S`` (pixels), the image shape
        the positions are scaled by.
    stars : astropy.table.Table or None
        One row per input star, in input order: ``x_input, y_input``, fitted
        ``x, y`` (pixels), ``flux`` (within the stamp), ``chi2`` (reduced,
        with ``variance``, the PSF's parameters shared among the fitted stars;
        else the residual power over the median star's),
        ``used`` and ``flags`` (``OFF_IMAGE``, ``EDGE``, ``MASKED``,
        ``NONFINITE`` for stamps it cannot use, ``STAR_REJECTED`` for outliers
        of the fit).  ``None`` for a model read with :meth:`from_table`.
    """

    def __init__(self, terms_images, order, oversampling, size, shape, stars=None, band_limit=None):
        self.terms_images = np.asarray(terms_images, dtype=float)
        self.band_limit = DEFAULT_BAND_LIMIT if band_limit is None else float(band_limit)
        self.order, self.oversampling, self.size = int(order), int(oversampling), int(size)
        self.shape = (int(shape[0]), int(shape[1]))
        self.stars = stars
        self._spectra = np.fft.fft2(np.fft.ifftshift(self.terms_images, axes=(-2, -1)))
        self._stamps = None

    # -- geometry -------------------------------------------------------------

    def _basis(self, x, y):
        hy, hx = (self.shape[0] - 1) / 2.0, (self.shape[1] - 1) / 2.0
        return _design((np.asarray(x, float) - hx) / hx, (np.asarray(y, float) - hy) / hy, self.order)

    # -- fitting --------------------------------------------------------------

    @classmethod
    def fit(cls, image, x, y, *, order=0, oversampling=DEFAULT_OVERSAMPLING, size=None, variance=None,
            mask=None, clip_sigma=CLIP_SIGMA, n_iter=_N_ITER, use=None, band_limit=DEFAULT_BAND_LIMIT,
            positions_fitted=False, gain=None):
        """Fit the effective PSF and its variation to the stars of one image.

        Parameters
        ----------
        image : (ny, nx) array_like
            Background-subtracted image, ``image[y, x]``.
        x, y : (K,) array_like
            Star positions, 0-based pixels (starting values: refined by the fit).
        order : int
            Polynomial order of the variation across the image (0: one PSF).
        oversampling : int
            ``N``, samples per pixel (>= 1).
        size : int, optional
            Stamp side ``S``, pixels (default :data:`DEFAULT_SIZE`); ``N S``
            must be even.
        variance : float or (ny, nx) array_like, optional
            Pixel noise variance (image units^2) of the background: stars are
            weighted by it and ``chi2`` is a reduced chi^2.
        gain : float, optional
            Electrons per image unit (e.g. WFPC2's ``ATODGAIN``, e-/DN): the
            star's own photon noise, ``flux / gain`` spread over its stamp,
            joins ``variance`` (without it, a bright star's chi^2 grows with
            its flux, its weight is too high and the clipping below rejects
            the brightest stars for their photon noise).  Needs ``variance``.
        mask : (ny, nx) array_like of bool, optional
            True at bad pixels; a star with one in its stamp is not used.
        clip_sigma : float or None
            With ``variance``, reject stars whose ``chi2`` exceeds the median
            by this many robust standard deviations (None: no rejection;
            without ``variance`` no star is rejected: an outlier is only one
            against the noise).  Rejection starts after the first step of the
            star positions (at the starting centroids a bright star's chi^2
            is its position error, not an outlier's) and takes at most
            :data:`_MAX_CLIP_ROUNDS` rounds, which do not count in ``n_iter``.
        n_iter : int
            Gauss-Newton steps of the star positions and fluxes at most (each
            followed by a PSF fit); fewer when the positions converge.
        use : (K,) bool array, optional
            Stars allowed in the fit (the others are fitted for flux and
            position only: held-out stars for cross-validation).
        positions_fitted : bool
            ``x, y`` are already fitted positions (e.g. a previous fit's
            ``stars["x"], stars["y"]``, for the folds of a cross-validation):
            they are the start as they are, without the centroid step below,
            and the fit converges in a pass or two.
        band_limit : float
            Largest frequency of the PSF along x and y, cycles/px (default
            :data:`DEFAULT_BAND_LIMIT`); coefficients beyond are zero.  It
            must be below ``N/2``: it is what tells a PSF from a sub-pixel
            warp of it (see :data:`DEFAULT_BAND_LIMIT`).

        Raises
        ------
        DataError
            Bad arguments (shapes, types, non-positive sizes).
        FitError
            Too few usable stars for ``N^2 T`` unknowns per frequency (needs
            ``MIN_STARS_PER_UNKNOWN`` times that), or their phases do not
            constrain the aliases.
        """
        image = _as_image(image, "image")
        x, y = _as_positions(x, y)
        variance = _as_variance(variance, image.shape)
        mask = _as_mask(mask, image.shape)
        N = _as_int(oversampling, "oversampling", 1)
        S = _as_int(DEFAULT_SIZE if size is None else size, "size", 4)
        if (N * S) % 2:
            raise DataError(f"size: oversampling x size must be even, got {N} x {S}")
        order = _as_int(order, "order", 0)
        T = len(polynomial_terms(order))
        # Start from the Gaussian-weighted centroids (eq:centroid, omega = 2 px):
        # the PSF's centre is defined by the same centroid, so they start in its
        # gauge up to the aliasing of the pixel sums; stamps are cut about them.
        if positions_fitted:
            x0, y0 = x, y
        else:
            start = measure_moments(image, x, y, CENTROID_OMEGA, mask=mask)
            moved = np.isfinite(start["x"]) & (np.asarray(start["flags"]) & fl.BAD_MOMENTS == 0)
            moved &= np.hypot(start["x"] - x, start["y"] - y) < 1.0
            x0, y0 = np.where(moved, start["x"], x), np.where(moved, start["y"], y)
        stamps, flags, noise, base, delta = _cut(image, mask, variance, x0, y0, S)
        K = x.size
        if not 0 < float(band_limit) <= N / 2:
            raise DataError(f"band_limit: must be in (0, {N / 2}] cycles/px for oversampling {N}, got {band_limit!r}")
        if gain is not None:
            if variance is None:
                raise DataError("gain: the stars' photon noise joins the background variance; give variance too")
            if isinstance(gain, bool) or not np.isscalar(gain) or not np.isfinite(gain) or gain <= 0:
                raise DataError(f"gain: must be a positive number (electrons per image unit), got {gain!r}")
        usable = flags == 0
        if variance is not None:
            usable &= np.isfinite(noise) & (noise > 0)
        if use is not None:
            usable &= np.asarray(use, bool)
        needed = int(np.ceil(MIN_STARS_PER_UNKNOWN * N * N * T))
        if usable.sum() < needed:
            raise FitError(f"{int(usable.sum())} usable stars (of {K}) for an effective PSF with "
                           f"oversampling {N} and {T} polynomial term(s): needs at least {needed}")
        model = cls(np.zeros((T, N * S, N * S)), order, N, S, image.shape, band_limit=band_limit)
        spec = np.fft.fft2(stamps)  # (K, S, S) coarse spectra
        flux = np.where(usable, spec[:, 0, 0].real, 1.0)
        flux = np.where(flux > 0, flux, 1.0)
        background = noise
        L = model._basis(base[:, 0] + delta[:, 0], base[:, 1] + delta[:, 1])
        fitted = usable.copy()
        live = flags == 0  # stars whose flux and position are fitted (held-out ones too)
        chi2 = np.full(K, np.nan)
        steps = clip_rounds = 0
        converged = False
        while True:
            if gain is not None:  # the star's photon noise, mean over its stamp (the weights are per stamp)
                noise = background + np.maximum(flux, 0.0) / (float(gain) * S * S)
            weight = np.where(usable, 1.0 / np.where(noise > 0, noise, 1.0), 0.0)
            model._solve(spec[fitted], delta[fitted], flux[fitted], weight[fitted], L[fitted])
            # fluxes in the convention of the unit-integral PSF at each star
            dc = (L @ model._spectra[:, 0, 0]).real / N**2
            flux[fitted] *= dc[fitted]
            held = live & ~fitted
            for _ in range(2 if held.any() else 0):
                flux[held], delta[held] = model._refine(spec[held], delta[held], flux[held], L[held])
            rss = model._rss(spec[live], delta[live], flux[live], L[live])
            # degrees of freedom: the PSF's parameters are shared by the fitted stars
            dof = S * S - 3 - np.where(fitted[live], model.n_parameters / fitted.sum(), 0.0)
            chi2[live] = rss / (noise[live] if variance is not None else 1.0) / dof
            if variance is None:
                chi2[live] /= np.median(chi2[fitted])
            if steps >= n_iter or converged:
                break
            if clip_sigma is not None and variance is not None and steps >= 1 and clip_rounds < _MAX_CLIP_ROUNDS:
                ref = chi2[fitted]
                med = np.median(ref)
                scale = max(_MAD_TO_SIGMA * np.median(np.abs(ref - med)), 1e-3 * med)
                new = usable & (chi2 <= med + clip_sigma * scale)
                if new.sum() < needed:
                    raise FitError(f"{int(new.sum())} stars left after rejecting outliers; needs {needed}")
                if not np.array_equal(new, fitted):
                    fitted = new
                    clip_rounds += 1
                    continue
            f_unit = flux[fitted] / dc[fitted]
            f_new, d_new = model._joint_step(spec[fitted], delta[fitted], f_unit, weight[fitted], L[fitted])
            # Backtrack if the step (linearised) does not lower the total chi^2.
            before = np.sum(weight[fitted] * rss[fitted[live]])
            for _ in range(6):
                if _probe(model, spec[fitted], d_new, f_new, weight[fitted], L[fitted]) <= before * (1 + 1e-9):
                    break
                f_new, d_new = 0.5 * (f_new + f_unit), 0.5 * (d_new + delta[fitted])
            moved = np.abs(d_new - delta[fitted]).max() if fitted.any() else 0.0
            flux[fitted], delta[fitted] = f_new * dc[fitted], d_new
            # the centre: shift every star by its PSF's weighted centroid
            with np.errstate(invalid="ignore", divide="ignore"):
                centre = _weighted_centroid(model._images(L[live]), N)
            if not np.isfinite(centre).all():
                raise FitError(f"order {order}: the PSF field has no weighted centroid at "
                               f"{int((~np.isfinite(centre).all(1)).sum())} star(s) (its flux vanishes there): "
                               "the stars do not constrain this order")
            delta[live] += centre
            L = model._basis(base[:, 0] + delta[:, 0], base[:, 1] + delta[:, 1])
            steps += 1
            # converged: one more solve at these positions, then stop
            converged = moved < _POSITION_TOL and steps >= 2
        flags[usable & ~fitted] |= fl.STAR_REJECTED
        pos = base + delta
        bad = flags & ~fl.STAR_REJECTED != 0
        model.stars = Table({"x_input": x, "y_input": y, "x": np.where(bad, np.nan, pos[:, 0]),
                             "y": np.where(bad, np.nan, pos[:, 1]), "flux": np.where(bad, np.nan, flux),
                             "chi2": np.where(bad, np.nan, chi2), "used": fitted, "flags": flags})
        model._stamps = (spec, base)
        return model

    def _solve(self, spec, delta, flux, weight, L):
        """Least-squares PSF spectra (one shared design for every coarse frequency)."""
        N, S = self.oversampling, self.size
        T = L.shape[1]
        q, nu = _alias_indices(N, S)
        alias = np.arange(-(N // 2), N - N // 2)
        # Phi[k, ay, ax, t] = F_k e^{-2 pi i (ax dx + ay dy)} L_t
        ex = np.exp(-2j * np.pi * alias[None, :] * delta[:, :1])
        ey = np.exp(-2j * np.pi * alias[None, :] * delta[:, 1:])
        phi = (flux[:, None, None, None] * ey[:, :, None, None] * ex[:, None, :, None] * L[:, None, None, :])
        j = np.arange(S) / S
        data = N * N * spec * np.exp(2j * np.pi * (j[None, :, None] * delta[:, 1, None, None]
                                                   + j[None, None, :] * delta[:, 0, None, None]))
        data = data * np.sqrt(weight)[:, None, None]
        phi = phi.reshape(len(flux), N, N, T) * np.sqrt(weight)[:, None, None, None]
        spectra = np.zeros((T, N * S, N * S), dtype=complex)
        for ay, ax, jy, jx in self._patterns():
            design = phi[:, ay][:, :, ax].reshape(len(flux), -1)
            sv = np.linalg.svd(design, compute_uv=False)
            if sv[-1] < 1e-6 * sv[0]:
                raise FitError(f"the stars' sub-pixel phases do not constrain the {design.shape[1]} aliases "
                               f"(condition {sv[0] / max(sv[-1], 1e-300):.1e}): add stars or lower the "
                               "oversampling")
            rhs = data[:, jy][:, :, jx].reshape(len(flux), -1)
            sol, *_ = np.linalg.lstsq(design, rhs, rcond=None)
            sol = sol.reshape(int(ay.sum()), int(ax.sum()), T, jy.size, jx.size)
            qy, qx = q[ay][:, jy], q[ax][:, jx]  # (aliases, coarse) fine indices
            spectra[:, qy[:, :, None, None], qx[None, None, :, :]] = sol.transpose(2, 0, 3, 1, 4)
        self._spectra = spectra
        self.terms_images = np.fft.fftshift(np.fft.ifft2(spectra).real, axes=(-2, -1))

    @property
    def n_parameters(self):
        """Complex PSF coefficients fitted: aliases inside the band times terms, summed over frequencies."""
        return sum(int(ay.sum() * ax.sum()) * jy.size * jx.size for ay, ax, jy, jx in self._patterns()) \
            * self.terms_images.shape[0]

    def _patterns(self):
        """Coefficients beyond the band limit are zero; coarse frequencies whose
        aliases inside the band are the same share one least-squares problem:
        ``(alias mask y, alias mask x, coarse jy, coarse jx)`` per group."""
        _, nu = _alias_indices(self.oversampling, self.size)
        inside = np.abs(nu) <= self.band_limit  # (alias, coarse j), per axis
        patterns, which = np.unique(inside.T, axis=0, return_inverse=True)
        which = which.ravel()
        return [(ay, ax, np.flatnonzero(which == py), np.flatnonzero(which == px))
                for py, ay in enumerate(patterns) for px, ax in enumerate(patterns)]

    def _joint_step(self, spec, delta, flux, weight, L, max_shift=0.25):
        """Gauss-Newton step of every star's flux and position with the PSF re-fitted
        (variable projection): the shifts of the PSF's aliases that a common
        change of the star positions would cause are projected out, so that the
        slow modes of alternating fits (star shifts smooth in sub-pixel phase,
        that the PSF nearly absorbs) converge in a few steps.  Needs the PSF
        solved at these ``delta, flux`` (:meth:`_solve`); returns new ``flux, delta``.
        """
        N, S = self.oversampling, self.size
        K, T = L.shape
        sw = np.sqrt(weight)
        t, tx, ty = self._coarse_model(L, delta, normalise=False)
        r = (spec - flux[:, None, None] * t) * sw[:, None, None]
        D = np.stack([t, flux[:, None, None] * tx, flux[:, None, None] * ty], 1) * sw[:, None, None, None]
        A = np.einsum("kpij,kqij->kpq", D.conj(), D, optimize=True).real
        b = np.einsum("kpij,kij->kp", D.conj(), r, optimize=True).real
        full = np.zeros((K, 3, K, 3))
        full[np.arange(K), :, np.arange(K), :] = A
        # E = D e^{+2 pi i j . delta / S}: the rows of the PSF's design are then
        # the same for every frequency of a group (the hat matrix H below).
        j = np.arange(S) / S
        E = D * np.exp(2j * np.pi * (j[None, :, None] * delta[:, 1, None, None]
                                     + j[None, None, :] * delta[:, 0, None, None]))[:, None]
        alias = np.arange(-(N // 2), N - N // 2)
        ey = np.exp(-2j * np.pi * alias[None, :] * delta[:, 1:])
        ex = np.exp(-2j * np.pi * alias[None, :] * delta[:, :1])
        phi = (sw * flux)[:, None, None, None] * ey[:, :, None, None] * ex[:, None, :, None] * L[:, None, None, :]
        for ay, ax, jy, jx in self._patterns():
            Q, _ = np.linalg.qr(phi[:, ay][:, :, ax].reshape(K, -1))
            H = Q @ Q.conj().T  # (K, K)
            Es = E[:, :, jy][:, :, :, jx].reshape(3 * K, -1)
            G = (Es.conj() @ Es.T).reshape(K, 3, K, 3)
            full -= (H[:, None, :, None] * G).real
        # The gauge: shifting (or scaling) every star by a polynomial of the field's order in
        # position, with the PSF field shifted (scaled) back, changes the pixels only at second
        # order -- exactly not at all for order 0, nearly not for order >= 1, where Gauss-Newton
        # would take large steps along it that the centroid condition below undoes.  The PSF's
        # normalisation and centroid fix the gauge: the step is kept orthogonal to it.
        gauge = np.zeros((K, 3, 3, T))
        gauge[:, 0, 0] = flux[:, None] * L
        gauge[:, 1, 1] = L
        gauge[:, 2, 2] = L
        # Known defect (tests/test_exact_blas_threads.py): fluxes (counts) and positions (px) differ in
        # scale by ~flux^2 here, dozens of flux modes sit at 1e-10 .. 1e-6 of the largest singular value,
        # about the cutoff, and the step moves by up to 1e-3 with the last bit of a product.  Solved in
        # scaled unknowns it does not, but the fit then converges worse in its n_iter steps.
        Q, _ = np.linalg.qr(gauge.reshape(3 * K, 3 * T))
        project = np.eye(3 * K) - Q @ Q.T
        full = project @ full.reshape(3 * K, 3 * K) @ project
        step = (project @ np.linalg.lstsq(full, project @ b.ravel(), rcond=1e-10)[0]).reshape(K, 3)
        step[:, 1:] = np.clip(step[:, 1:], -max_shift, max_shift)
        return flux + step[:, 0], delta + step[:, 1:]

    def _star_spectra(self, L, normalise=True):
        """Fine PSF spectra at positions with basis values ``L``, (K, M, M), of unit integral
        (the samples sum to ``N^2``)."""
        spectra = np.einsum("kt,tyx->kyx", L, self._spectra)
        return spectra * (self.oversampling**2 / spectra[:, :1, :1].real) if normalise else spectra

    def _images(self, L):
        """The PSF images at the stars (K, M, M), samples summing to ``N^2``: the basis values
        times the term images (linear: no FFT per star)."""
        scale = self.oversampling**2 / (L @ self._spectra[:, 0, 0]).real
        return np.matmul(L * scale[:, None], self.terms_images.reshape(len(self.terms_images), -1)).reshape(
            (len(L),) + self.terms_images.shape[1:])

    def _coarse_model(self, L, delta, normalise=True, derivatives=True):
        """Coarse spectra of the stars (basis values ``L``, offsets ``delta``), of unit flux if
        ``normalise``, and their (dx, dy) derivatives: the terms' aliases ``C[t, ay, jy, ax, jx]``
        gathered once and contracted with each star's phases -- no ``M x M`` spectrum per star."""
        N, S = self.oversampling, self.size
        K, T = L.shape
        q, nu = _alias_indices(N, S)
        C = self._spectra[:, q[:, :, None, None], q[None, None, :, :]]  # (T, ay, jy, ax, jx)
        scale = N**2 / (L @ self._spectra[:, 0, 0]).real if normalise else np.ones(K)
        Lk = L * scale[:, None]
        gy = np.exp(-2j * np.pi * nu[None] * delta[:, 1, None, None])  # (K, a, j)
        gx = np.exp(-2j * np.pi * nu[None] * delta[:, 0, None, None])
        dnu = -2j * np.pi * nu[None]
        # terms and x aliases in one batched product per coarse x frequency:
        # (jx, ay jy, t ax) @ (jx, t ax, K), the stars' basis values folded into their phases
        Cj = C.transpose(4, 1, 2, 0, 3).reshape(S, N * S, T * N)
        phase = Lk.T[:, None, None, :] * gx.transpose(1, 2, 0)[None]  # (t, ax, jx, K)
        hx = np.matmul(Cj, phase.transpose(2, 0, 1, 3).reshape(S, T * N, K)).reshape(S, N, S, K)
        gyt = gy.transpose(1, 2, 0)[None] / N**2  # (1, ay, jy, K)
        t = (hx * gyt).sum(1).transpose(2, 1, 0)  # y aliases: elementwise products summed
        if not derivatives:
            return t, None, None
        dphase = phase * dnu[0][None, :, :, None]
        hdx = np.matmul(Cj, dphase.transpose(2, 0, 1, 3).reshape(S, T * N, K)).reshape(S, N, S, K)
        tx = (hdx * gyt).sum(1).transpose(2, 1, 0)
        ty = (hx * (gyt * dnu[0][None, :, :, None])).sum(1).transpose(2, 1, 0)
        return t, tx, ty

    def _rss(self, spec, delta, flux, L):
        """Residual power of each star (pixel units, Parseval), unit-integral PSF convention."""
        t, _, _ = self._coarse_model(L, delta, derivatives=False)
        return np.sum(np.abs(spec - flux[:, None, None] * t) ** 2, axis=(1, 2)) / self.size**2

    def _refine(self, spec, delta, flux, L):
        """One Gauss-Newton step of each star's flux and position, the PSF fixed."""
        S = self.size
        t, tx, ty = self._coarse_model(L, delta)
        r = spec - flux[:, None, None] * t
        D = np.stack([t, flux[:, None, None] * tx, flux[:, None, None] * ty], 1).reshape(len(flux), 3, S * S)
        A = np.einsum("kpj,kqj->kpq", D.conj(), D).real
        b = np.einsum("kpj,kj->kp", D.conj(), r.reshape(len(flux), -1)).real
        step = np.linalg.solve(A, b[..., None])[..., 0]
        step[:, 1:] = np.clip(step[:, 1:], -0.5, 0.5)
        return flux + step[:, 0], delta + step[:, 1:]

    # -- evaluation -----------------------------------------------------------

    def evaluate(self, x, y, *, recenter=True):
        """The PSF images at positions: (n, M, M), unit sum, centroid on ``[M//2, M//2]``.

        Positions are 0-based pixels of the image the model was fitted to; the
        polynomial is not extrapolated beyond it (positions off the image
        raise).  With ``recenter`` each image is shifted (exactly, in Fourier
        space) so that its weighted centroid (eq:centroid, ``omega = 2`` px)
        is at the array centre.
        """
        x, y = _as_positions(x, y)
        ny, nx = self.shape
        with np.errstate(invalid="ignore"):
            off = ~(np.isfinite(x) & np.isfinite(y) & (x >= -0.5) & (x <= nx - 0.5) & (y >= -0.5)
                    & (y <= ny - 0.5))
        if off.any():
            raise DataError(f"PSF model evaluated at {int(off.sum())} position(s) off its {nx} x {ny} image")
        L = self._basis(x, y)
        spectra = self._star_spectra(L)
        images = np.fft.fftshift(np.fft.ifft2(spectra).real, axes=(-2, -1))
        if recenter:
            c = _weighted_centroid(images, self.oversampling)
            M = images.shape[-1]
            nu = np.fft.fftfreq(M, d=1.0 / self.oversampling)
            phase = np.exp(2j * np.pi * (nu[None, None, :] * c[:, 0, None, None]
                                         + nu[None, :, None] * c[:, 1, None, None]))
            images = np.fft.fftshift(np.fft.ifft2(spectra * phase).real, axes=(-2, -1))
        return images / images.sum(axis=(1, 2), keepdims=True)

    # -- diagnostics ----------------------------------------------------------

    def residual_images(self, index=None):
        """Star minus model stamps (S, S) for fitted stars, centred on the star's pixel.

        Parameters
        ----------
        index : array_like of int, optional
            Rows of :attr:`stars` (default all); rows whose stamp could not be
            used hold NaN.
        """
        if self._stamps is None:
            raise DataError("this PSF model carries no stars (read from a table); refit it")
        spec, base = self._stamps
        s = self.stars
        idx = np.arange(len(s)) if index is None else np.atleast_1d(np.asarray(index, int))
        ok = (np.asarray(s["flags"])[idx] & ~fl.STAR_REJECTED) == 0
        out = np.full((idx.size, self.size, self.size), np.nan)
        k = idx[ok]
        if k.size:
            pos = np.stack([np.asarray(s["x"])[k], np.asarray(s["y"])[k]], -1)
            t, _, _ = self._coarse_model(self._basis(pos[:, 0], pos[:, 1]), pos - base[k], derivatives=False)
            r = np.fft.ifft2(spec[k] - np.asarray(s["flux"])[k, None, None] * t).real
            out[ok] = np.fft.fftshift(r, axes=(-2, -1))
        return out

    # -- persistence ----------------------------------------------------------

    def to_table(self):
        """One row per polynomial term: ``p, q`` (Legendre degrees) and ``image`` (M x M)."""
        terms = polynomial_terms(self.order)
        table = Table({"p": [t[0] for t in terms], "q": [t[1] for t in terms], "image": self.terms_images})
        table.meta.update(model="PixelPSFField", order=self.order, oversampling=self.oversampling,
                          band_limit=self.band_limit,
                          size=self.size, shape=list(self.shape), centre_index=(self.oversampling * self.size) // 2,
                          basis="P(x) = sum_t L_p(u) L_q(v) image_t, u, v = position scaled to [-1, 1] over shape")
        return table

    @classmethod
    def from_table(cls, table):
        """Rebuild a model (without its stars) from :meth:`to_table` output."""
        meta = table.meta
        try:
            order, N, S, shape = int(meta["order"]), int(meta["oversampling"]), int(meta["size"]), meta["shape"]
        except KeyError as err:
            raise DataError(f"pixel PSF table lacks meta key {err.args[0]!r}") from None
        terms = polynomial_terms(order)
        if [(int(p), int(q)) for p, q in zip(table["p"], table["q"])] != terms:
            raise DataError(f"pixel PSF table does not hold the {len(terms)} terms of order {order} in order")
        return cls(np.asarray(table["image"], float), order, N, S, shape, band_limit=meta.get("band_limit"))


def _probe(model, spec, delta, flux, weight, L):
    """Total weighted residual power of the fitted stars with the PSF re-solved at trial parameters."""
    probe = PixelPSFField(model.terms_images, model.order, model.oversampling, model.size, model.shape,
                          band_limit=model.band_limit)
    probe._solve(spec, delta, flux, weight, L)
    dc = (L @ probe._spectra[:, 0, 0]).real / model.oversampling**2
    return float(np.sum(weight * probe._rss(spec, delta, flux * dc, L)))


def _as_int(value, name, minimum):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise DataError(f"{name}: must be an integer >= {minimum}, got {value!r}")
    return int(value)
