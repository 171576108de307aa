"""Intrinsic Gaussian-weighted moments through an effective PSF image: :func:`measure_deconvolved`.

Why and what
    :mod:`ksbcore.deconvolve` derives the exact PSF correction: with kernels
    ``K_f`` such that ``K_f * p = f w_{omega_t}`` (``f`` a monomial, ``w``
    eq:w_Gaussian), the weighted sums of the observed image are the intrinsic
    galaxy's moments at ``omega_t``, for any PSF ``p``.  In Fourier space
    ``K_f^ = (f w)^ / conj(p^)``, so by Parseval

    .. math::
        \\sum_m o[m]\\, K_f[m - x_0] = \\sum_m \\tilde\\imath[m]\\,
        (f w_{\\omega_t})(m - x_0), \\qquad
        \\tilde\\imath = \\mathcal F^{-1}\\!\\left[\\hat o / \\hat p\\right],

    i.e. the intrinsic moments are the ordinary Gaussian-weighted moments
    (eq:iij_def, eq:jij_def, centroid eq:centroid) of the *deconvolved* stamp
    ``i~`` -- exactly, as long as ``(f w)^`` vanishes beyond the stamp's band
    ``|nu| < 1/2`` cycle/px (then the pixel samples of ``f w`` carry it
    whole).  So each galaxy costs one real FFT of its stamp and a product
    with the inverse of the PSF's transfer function at its position; the
    centroid (the Newton steps of :func:`ksbcore.measure_moments`) and the
    moments are then summed in Fourier space against the analytic transforms
    of the weighted monomials, two small separable matrix products per step
    (:mod:`ksbcore.exact_kernels`; no inverse FFT, no weight truncation).  The
    result is a ``measure_moments`` table at ``omega = omega_t``, already
    corrected for the PSF: :func:`ksbcore.correct` with ``stages="d"``
    (camera) and :func:`ksbcore.shear` take it unchanged.

Speed (``python benchmarks/exact_speed.py``)
    A PSF field's transfer functions are linear in its polynomial terms, so
    at each galaxy they are the basis values times the terms' transforms on
    the stamp's band (exact: no interpolation between grid nodes), computed
    once per chip and stamp side and kept with the field; the FFTs and
    products run in single precision (:data:`ksbcore.exact_kernels.FFT_DTYPE`,
    proven against the closed forms of ``tests/test_exact.py``: moments to
    7e-7 of the 1e-6 bound for the field, 3e-7 for one PSF, centroids to
    1e-7 px; 2e-11 in double precision), and on one BLAS thread
    (:func:`ksbcore.moment_kernels.single_blas_thread`: the same bits
    whatever the process's thread count; large bands take a threaded path).
    On one core, 361 galaxies of an 800-px chip through an order-1 field,
    kernels built in the call (the chip's first): 0.05-0.07 ms CPU per
    galaxy, 0.19-0.25 x GalSim's KSB in the same run, 0.06-0.08 ms (0.23-0.29
    x) with ``e1_err, e2_err``, 0.045-0.053 ms (0.15-0.19 x) for a chip's
    second call, measured with the machine loaded 6-10x on 2 cores (before
    this profile-guided pass: 0.29-0.33 x KSB).  Where the time goes (CPU, one
    call, loaded machine): the moment sums and Newton steps ~30%, the
    transfer functions at the galaxies ~15% and their DFT once per stamp side
    ~10%, the FFTs ~20%, the stamp gather ~10%, g^2, the band limit and the
    table the rest.

When it cannot be exact (flag ``DECONVOLUTION_UNRESOLVED``)
    * Out of band: ``(x^4 w)^ / p^`` has more than :data:`OUT_OF_BAND_TOLERANCE`
      of its weight beyond ``1/2`` cycle/px (``omega_t`` too small for the
      pixels: ``omega_t <~ 1.8`` px for the WF PSF);
    * Too narrow a stamp: the stamp is periodic for the FFT, so it must hold
      the weight's fourth-order kernel (out to ~6 ``omega_t``) and the PSF's
      wings: the side is chosen as ``max(AUTO_STAMP_OMEGA omega_t, PSF side)``
      and an object whose stamp (``stamp_size``) is narrower than
      :data:`MIN_STAMP_OMEGA` ``omega_t`` is flagged.  (The periodic kernels
      of :class:`ksbcore.deconvolve.DeconvolvedWeight` at 12.3 ``omega_t``
      gave ``J_1111 = -274`` for a true +133.  Deconvolving the stamp and
      weighting in real space is less fragile -- a compact Gaussian galaxy
      still comes out exact at 10.7 ``omega_t`` -- but light of a large galaxy
      or of the PSF's wings that crosses the stamp's edge is folded back by
      the periodic deconvolution, so the rule is kept, conservatively.)

Noise (``variance``)
    The moments are linear in the pixels, ``I_f = sum_m o[m] K_f[m - x_0]``,
    so for uncorrelated pixel noise of variance ``sigma^2`` (the stamp's mean
    of ``variance``) ``cov(I_f, I_g) = sigma^2 S^-2 sum_nu (f w)^ conj((g w)^)
    / |p^|^2`` (Parseval) with the analytic transforms of the weighted
    monomials; ``e1_err, e2_err`` follow as in :func:`ksbcore.measure_moments`
    (centroid held fixed).  The deconvolution raises the noise of e by the
    PSF's sharpening of the weight, ``|p^|^-1`` where ``(f w)^`` is not small.

Conventions: :mod:`ksbcore.conventions`; flags :mod:`ksbcore.flags`.
"""

import numpy as np

from . import arguments
from . import flags as fl
from .epsf import PixelPSFField
from .errors import DataError
from .exact_kernels import (FFT_DTYPE, ORDER, coarse_spectra, cut_stamps, deconvolved_spectra, field_cache,
                            fourier_moments, stamp_band, stamp_image)
from .moment_kernels import measure_all, single_blas_thread
from .moments import (CHUNK_PIXELS, DEFAULT_CENTROID_TOL, DEFAULT_MAX_ITER, STAMP_MARGIN, TRUNCATION_K, _as_image,
                      _as_mask, _as_omega, _as_positions, _as_variance, _table)
from .noise_bias import NOISE_BIAS_COLUMNS, correction_name, deconvolved_bias, per_galaxy
from .renoise import RENOISE_SEED, estimator_terms, renoise_bias

__all__ = ["measure_deconvolved", "psf_radius2", "MIN_STAMP_OMEGA", "AUTO_STAMP_OMEGA", "OUT_OF_BAND_TOLERANCE"]

#: Stamp side (in units of omega_t) below which an object is flagged.
MIN_STAMP_OMEGA = 15.0
#: Stamp side chosen, in units of omega_t (rounded up to a multiple of 8 px).
AUTO_STAMP_OMEGA = 16.0
#: Largest fraction of ``|(x^4 w)^ / p^|`` beyond 1/2 cycle/px for an exact measurement.
OUT_OF_BAND_TOLERANCE = 1e-4
#: Relative |p^| below which the PSF's transfer function is taken as zero (no information).
OTF_FLOOR = 1e-8
#: Stellar weight width (pixels) of the PSF radius g that sets omega_t (the paper's omega*).
OMEGA_STAR = 2.0
_PIXEL_FLAGS = fl.EDGE | fl.MASKED | fl.NONFINITE | fl.OFF_IMAGE
_CHUNK = 512  # galaxies per batch of FFTs (bounds the memory: ~2 (S, S) arrays each)


def psf_radius2(psf_image, oversampling):
    """``g^2`` (pixels^2) of an oversampled PSF: its Gaussian-weighted moments at
    omega* = 2 px inverted as for a Gaussian, ``P = (J^-1 - omega*^-2 I)^-1``,
    ``g^2 = (P_11 + P_22)/2`` (eq:pij_decomp; the improved chain's ``g``).

    The moments are :func:`ksbcore.measure_moments`' (its centroid and sums,
    :func:`ksbcore.moment_kernels.measure_all`, without building its table)."""
    psf = np.asarray(psf_image, float)
    M = psf.shape[-1]
    N = oversampling
    omega = np.array([OMEGA_STAR * N])
    _, _, sums, _, _, _ = measure_all(psf, None, None, np.array([M // 2], float), np.array([M // 2], float), omega,
                                      np.ceil(TRUNCATION_K * omega).astype(np.intp), margin=STAMP_MARGIN,
                                      max_iter=DEFAULT_MAX_ITER, tol=DEFAULT_CENTROID_TOL, recenter=True,
                                      chunk_pixels=CHUNK_PIXELS)
    m = sums[0]  # m[q, p] = sum dy^q dx^p w I
    J = np.array([[m[0, 2], m[1, 1]], [m[1, 1], m[2, 0]]]) / m[0, 0] / N**2
    P = np.linalg.inv(np.linalg.inv(J) - np.eye(2) / OMEGA_STAR**2)
    return 0.5 * (P[0, 0] + P[1, 1])


class _Transfer:
    """A PSF's transfer function on stamps of side S: per position, and its out-of-band limit.

    Transfer functions, ``g^2`` and the out-of-band limit of a PSF field are
    cached on the field (:func:`ksbcore.exact_kernels.field_cache`): a chip's
    galaxies measured in several calls pay for them once.
    """

    def __init__(self, psf, oversampling):
        self.N = int(oversampling)
        if isinstance(psf, PixelPSFField):
            if psf.oversampling != self.N:
                raise DataError(f"oversampling={self.N} but the PSF model has {psf.oversampling}")
            self.field = psf
            self.images = psf.terms_images
            self.cache = field_cache(psf)
        else:
            self.field = None
            arr = np.asarray(psf, dtype=float)
            if arr.ndim != 2 or arr.shape[0] != arr.shape[1] or arr.shape[0] % self.N or arr.shape[0] % 2:
                raise DataError(f"psf_image: must be a square 2-D array with an even side divisible by "
                                f"oversampling={self.N}, got shape {arr.shape}")
            if not (np.all(np.isfinite(arr)) and arr.sum() > 0):
                raise DataError("psf_image: must be finite with a positive sum")
            self.images = arr[None]
            self.cache = {}
        self.side = self.images.shape[-1] // self.N  # pixels
        # a field of order 0 is one PSF: its transfer function is shared by every position
        self.constant = self.field is None or self.images.shape[0] == 1

    @property
    def g2(self):
        """``g^2`` (pixels^2) of the PSF at the chip centre (:func:`psf_radius2`)."""
        if "g2" not in self.cache:
            if self.field is None:
                centre = self.images[0]
            else:
                ny, nx = self.field.shape
                # not recentred: psf_radius2 measures about the weighted centroid anyway
                centre = self.field.evaluate([(nx - 1) / 2], [(ny - 1) / 2], recenter=False)[0]
            self.cache["g2"] = psf_radius2(centre / centre.sum(), self.N)
        return self.cache["g2"]

    def inverse(self, band, x, y, power=False):
        """``1 / p^`` of the normalised transfer function on a stamp's
        :class:`~ksbcore.exact_kernels.Band`, ``(n, rows, cols)`` at the positions
        (``(1, rows, cols)`` for one PSF), zero
        where ``|p^| <=`` :data:`OTF_FLOOR`; with ``power`` also ``|p^|^-2`` (for the
        noise sums), both in the precision of the FFTs (:data:`~ksbcore.exact_kernels.FFT_DTYPE`)."""
        S = band.S
        coarse = coarse_spectra(self.images, self.N, band, cache=self.cache)
        key = ("band", S, band.rows.size, band.cols)
        real = np.float32 if FFT_DTYPE == np.complex64 else np.float64
        if self.constant:
            otf = coarse.sum(0, keepdims=True)
            otf = otf / otf[:, :1, :1].real
            re, im = otf.real.astype(real), otf.imag.astype(real)
        else:
            # normalised through the basis values: p^(0) = sum_t L_t c_t(0) = 1 at every position;
            # the real and imaginary parts in two real products (contiguous real arrays below)
            L = self.field._basis(x, y)
            L = (L / (L @ coarse[:, 0, 0].real)[:, None]).astype(real)
            terms_re, terms_im = self.cache.setdefault(key + ("terms",), (
                coarse.real.astype(real).reshape(len(coarse), -1), coarse.imag.astype(real).reshape(len(coarse), -1)))
            shape = (len(L),) + coarse.shape[1:]
            re, im = np.matmul(L, terms_re).reshape(shape), np.matmul(L, terms_im).reshape(shape)
        # 1 / p^ = conj(p^) / |p^|^2
        abs2 = re * re
        abs2 += im * im
        good = abs2 > OTF_FLOOR**2
        if good.all():
            inverse_abs2 = np.reciprocal(abs2, out=abs2)
        else:
            inverse_abs2 = np.where(good, 1.0 / np.where(good, abs2, 1.0), 0.0).astype(abs2.dtype)
        inverse = np.empty(re.shape, FFT_DTYPE)
        np.multiply(re, inverse_abs2, out=inverse.real)
        np.multiply(im, inverse_abs2, out=inverse.imag)
        np.negative(inverse.imag, out=inverse.imag)
        return inverse, (inverse_abs2 if power else None)

    def min_omega(self):
        """Smallest omega_t whose fourth-order kernel ``(x^4 w)^ / p^`` keeps all but
        :data:`OUT_OF_BAND_TOLERANCE` of its weight inside the pixel band (the PSF at
        the chip centre, on its own grid; bisection, to 0.01 px)."""
        if "min_omega" not in self.cache:
            M = self.N * self.side
            # the PSF is real: its transfer function's modulus is even, the half plane holds it
            otf = np.fft.rfft2(np.fft.ifftshift(self.images.sum(0)))
            otf = otf / otf[0, 0].real
            nu_x, nu_y = np.fft.rfftfreq(M, d=1.0 / self.N), np.fft.fftfreq(M, d=1.0 / self.N)
            mirrored = np.where((nu_x == 0) | (nu_x == nu_x.max()), 1.0, 2.0)  # columns the half plane has twice
            good = np.abs(otf) > OTF_FLOOR
            inv = np.where(good, 1.0 / np.where(good, np.abs(otf), 1.0), 0.0) * mirrored
            in_x, in_y = np.abs(nu_x) < 0.5, np.abs(nu_y) < 0.5
            # |(x^4 w)^| / |p^| (up to a constant; eq:w_Gaussian's transform, 4th derivative) is
            # f_x(nu_x) f_y(nu_y) / |p^|: its sums over the plane and beyond the band are
            # products of inv with the two profiles
            beyond_rows, inside_rows = inv[~in_y], inv[in_y][:, ~in_x]

            def leaks(w):
                c = 2 * np.pi**2 * w**2
                fx = np.abs(16 * c**4 * nu_x**4 - 48 * c**3 * nu_x**2 + 12 * c**2) * np.exp(-c * nu_x**2)
                fy = np.exp(-c * nu_y**2)
                out = fy[~in_y] @ beyond_rows @ fx + fy[in_y] @ inside_rows @ fx[~in_x]
                return out > OUT_OF_BAND_TOLERANCE * (fy @ inv @ fx)

            lo, hi = 0.3, 20.0
            if leaks(hi):
                self.cache["min_omega"] = np.inf
            else:
                while hi - lo > 0.01:
                    mid = 0.5 * (lo + hi)
                    lo, hi = (mid, hi) if leaks(mid) else (lo, mid)
                self.cache["min_omega"] = hi
        return self.cache["min_omega"]


def measure_deconvolved(image, x, y, omega, psf_image, *, oversampling=4, variance=None, mask=None,
                        omega_t=None, stamp_size=None, noise_bias=False, seed=RENOISE_SEED,
                        unit_noise=None):
    """Intrinsic (PSF-free) Gaussian-weighted moments of galaxies through an effective PSF.

    Parameters
    ----------
    image : (ny, nx) array_like
        Background-subtracted image, ``image[y, x]``; a masked array's mask
        joins ``mask`` (:mod:`ksbcore.arguments`, as for ``measure_moments``).
    x, y : (G,) array_like
        Starting positions, 0-based pixels (e.g. ``measure_moments`` centroids);
        a Quantity in ``u.pix`` is converted, another unit refused; ``x``,
        ``y`` and array ``omega``/``omega_t`` must have one length.
    omega : float or (G,) array_like
        The galaxies' observed weight width, pixels (as for ``measure_moments``):
        the intrinsic moments are weighted with ``omega_t = sqrt(omega^2 + g^2)``
        (eq:omega_g, ``g`` of :func:`psf_radius2` for the PSF at the chip
        centre), the width the improved chain's moments have after its
        isotropic correction.
    psf_image : (M, M) array or ksbcore.epsf.PixelPSFField
        The oversampled effective PSF (:func:`ksbcore.build_psf_image`), or a
        PSF field evaluated at each galaxy's position.
    oversampling : int
        Samples per pixel of ``psf_image`` (default 4).
    variance : float or (ny, nx) array_like, optional
        Pixel noise variance: adds ``flux_err, e1_err, e2_err``.
    mask : (ny, nx) array_like of bool, optional
        True at bad pixels (the object is flagged ``MASKED``: a stamp with a
        hole cannot be deconvolved).
    omega_t : float or (G,) array_like, optional
        The intrinsic weight width itself, pixels (overrides ``omega``).
    stamp_size : int, optional
        Stamp side, pixels, for every object (default: from ``omega_t``).
    noise_bias : bool or {"none", "second_order", "renoise", "renoise_selection"}
        With ``variance``: add each galaxy's noise bias of ``e1, e2`` and of
        its term ``G_i`` of the shear susceptibility, the centroid's noise
        included, as columns ``e1_noise_bias, e2_noise_bias, G_noise_bias``
        (zero for zero noise): ``"second_order"`` (or True) the second-order
        series (:mod:`ksbcore.noise_bias`), ``"renoise"`` the extrapolation
        to zero noise of copies of the pixels with more noise
        (:mod:`ksbcore.renoise`: four more measurements of each galaxy; the
        second-order series for a galaxy with a flagged copy);
        ``"renoise_selection"`` measures as ``"renoise"`` (its selection
        response is the sample's: :mod:`ksbcore.selection_response`).
    seed : int or sequence of int
        Of the ``"renoise"`` copies' noise (``numpy.random.default_rng``).
    unit_noise : (ny, nx) array, optional
        That noise over the pixel sigma itself, instead of the draw from ``seed``
        (:func:`ksbcore.renoise.renoise_bias`).

    Returns
    -------
    astropy.table.Table
        One row per input, in order: the columns of
        :func:`ksbcore.measure_moments` at ``omega = omega_t`` (``x, y`` the
        intrinsic weighted centroid, ``x_input, y_input``, ``flux``, ``j11 ...
        j2222``, ``d2, e1, e2, lam, mu1, mu2, nu1, nu2``, ``n_iter``,
        ``flags``), plus ``omega_t`` and ``stamp`` (its side, px), and with
        ``variance`` ``flux_err, e1_err, e2_err`` (and with ``noise_bias`` the
        three bias columns).  ``flags`` adds
        ``DECONVOLUTION_UNRESOLVED`` (above) and ``EDGE`` / ``MASKED`` /
        ``NONFINITE`` / ``OFF_IMAGE`` for a stamp that cannot be deconvolved;
        those rows hold NaN in every measured column.
    """
    # the public boundary (ksbcore.arguments): masked arrays, pixel Quantities, exact lengths
    image, mask, variance = arguments.image_inputs(image, mask, variance)
    x, y = arguments.pixels(x, "x"), arguments.pixels(y, "y")
    if not isinstance(psf_image, PixelPSFField):
        psf_image = arguments.numbers(psf_image, "psf_image", unit=None, allow_scalar=False, ndim=2)
    if omega is not None:
        omega = arguments.pixels(omega, "omega")
    if omega_t is not None:
        omega_t = arguments.pixels(omega_t, "omega_t")
    arguments.matching_lengths(x=x, y=y, **({"omega": omega} if omega is not None else {}),
                               **({"omega_t": omega_t} if omega_t is not None else {}))
    image = _as_image(image, "image")
    x, y = _as_positions(x, y)
    G = x.size
    variance = _as_variance(variance, image.shape)
    mask = _as_mask(mask, image.shape)
    transfer = _Transfer(psf_image, oversampling)
    if omega_t is None:
        w_t = np.sqrt(_as_omega(omega, G) ** 2 + transfer.g2)
    else:
        w_t = _as_omega(omega_t, G)
    if stamp_size is None:
        S_all = np.maximum(8 * np.ceil(AUTO_STAMP_OMEGA * w_t / 8), 8 * np.ceil(transfer.side / 8)).astype(int)
    else:
        S_all = np.full(G, int(stamp_size))
        if S_all[0] < transfer.side or S_all[0] % 2:
            raise DataError(f"stamp_size: must be even and at least the PSF's side ({transfer.side} px), "
                            f"got {stamp_size}")
    correction = per_galaxy(correction_name(noise_bias))
    if correction != "none" and variance is None:
        raise DataError("noise_bias: needs the pixel noise variance (variance=...)")
    with single_blas_thread():  # the same bits whatever the process's BLAS threads (large bands thread)
        x0, y0, M, V, flags, n_iter, bias = _measure_groups(stamp_image(image), mask, variance, x, y, w_t, S_all,
                                                            transfer, correction != "none")
        min_omega = transfer.min_omega()
    unresolved = (S_all < MIN_STAMP_OMEGA * w_t) | (w_t < min_omega)

    def finish(x0, y0, M, flags, n_iter):
        with np.errstate(over="ignore", invalid="ignore"):
            table = _table(x, y, w_t, x0, y0, M, None, flags, n_iter, True)
        table["flags"] = np.asarray(table["flags"], np.int64) | np.where(unresolved, fl.DECONVOLUTION_UNRESOLVED, 0)
        return table

    table = finish(x0, y0, M, flags, n_iter)
    if V is not None:
        _errors(table, V)
    if correction == "renoise":
        def measure_copy(copy):  # as the data: same start, stamps, band and flags
            with single_blas_thread():
                x0c, y0c, Mc, _, flags_c, n_c, _ = _measure_groups(stamp_image(copy), mask, None, x, y, w_t,
                                                                   S_all, transfer)
            copy_table = finish(x0c, y0c, Mc, flags_c, n_c)
            # a flagged copy (the galaxy at its limit with more noise) has no usable terms
            return np.where((np.asarray(copy_table["flags"]) == 0)[:, None], estimator_terms(copy_table), np.nan)

        renoised = renoise_bias(measure_copy, image, variance, estimator_terms(table), seed=seed,
                                unit_noise=unit_noise)
        # where a copy is flagged the extrapolation has no curve to follow: the second-order series there
        bias = np.where(np.all(np.isfinite(renoised), 1)[:, None], renoised, bias)
    if bias is not None:
        for name, values in zip(NOISE_BIAS_COLUMNS, bias.T):
            table[name] = values
    return _assemble(table, x, y, w_t, S_all)


def _measure_groups(pixels, mask, variance, x, y, w_t, S_all, transfer, noise_bias=False):
    """Centroids ``x0, y0``, sums ``M`` (G, 5, 5), noise sums ``V`` (G, 4, 4; None without
    ``variance``), flags, Newton steps and, with ``noise_bias``, the noise biases (G, 3;
    :func:`ksbcore.noise_bias.deconvolved_bias`) of every object, per stamp side in chunks: one
    batched real FFT of the stamps, a product with the inverse transfer function at each
    position, the centroid and moments summed in Fourier space (ksbcore.exact_kernels)."""
    G = x.size
    flags = np.zeros(G, dtype=np.int64)
    x0, y0 = np.full(G, np.nan), np.full(G, np.nan)
    M = np.full((G, ORDER + 1, ORDER + 1), np.nan)
    V = None if variance is None else np.full((G, 4, 4), np.nan)
    bias = np.full((G, len(NOISE_BIAS_COLUMNS)), np.nan) if noise_bias else None
    n_iter = np.zeros(G, dtype=np.int64)
    for S in np.unique(S_all):
        S = int(S)
        group = np.flatnonzero(S_all == S)
        for start in range(0, group.size, _CHUNK):
            idx = group[start:start + _CHUNK]
            stamps, flags[idx], base, sigma2 = cut_stamps(pixels, mask, variance, x[idx], y[idx], S)
            cut = (flags[idx] & _PIXEL_FLAGS) == 0
            if not cut.all():  # only the stamps that can be deconvolved go on
                stamps, base = stamps[cut], base[cut]
                sigma2 = None if sigma2 is None else sigma2[cut]
            k = idx[cut]
            if not k.size:
                continue
            band = stamp_band(S, w_t[k].min())
            inverse, inverse_power = transfer.inverse(band, x[k], y[k], power=V is not None)
            origin = base - S // 2  # image pixel of stamp index (0, 0)
            spectra = deconvolved_spectra(stamps, inverse, band)
            u, v, M[k], f, n_iter[k] = fourier_moments(spectra, band, x[k] - origin[:, 0], y[k] - origin[:, 1],
                                                        w_t[k], max_iter=DEFAULT_MAX_ITER,
                                                        tol=DEFAULT_CENTROID_TOL)
            x0[k], y0[k] = u + origin[:, 0], v + origin[:, 1]
            flags[k] |= f
            if V is not None:
                V[k] = _noise_sums(inverse_power, w_t[k], sigma2, band)
            if bias is not None:
                bias[k] = deconvolved_bias(spectra, band, u, v, w_t[k], inverse_power, sigma2)
    return x0, y0, M, V, flags, n_iter, bias


def _noise_sums(inverse_power, w_t, sigma2, band):
    """cov(I_f, I_g) of the weighted sums of 1, x^2, xy, y^2 through the deconvolved kernels (Parseval):
    ``sigma^2 S^-2 sum_nu (f w)^ conj((g w)^) / |p^|^2``, the transforms of eq:w_Gaussian's
    weighted monomials separable, ``i^(a+b) r_a(nu_x) r_b(nu_y)`` with real ``r``, so each
    pair of monomials is two small products with ``|p^|^-2`` (``inverse_power``, (n or 1,
    rows, cols), the stamp's :class:`~ksbcore.exact_kernels.Band` of the real-FFT half plane)."""
    c = (2 * np.pi**2 * w_t**2)[:, None]

    def real_factors(nu):  # r_p(nu) = (2 pi)^-p d^p/dnu^p exp(-c nu^2), p = 0, 1, 2
        g = np.exp(-c * nu**2)
        return np.stack([g, -2 * c * nu * g, (4 * c**2 * nu**2 - 2 * c) * g], 1) / (2 * np.pi) ** np.arange(3)[:, None]

    rx, ry = real_factors(band.nu_x), real_factors(band.nu_y)
    powers = ((0, 0), (2, 0), (1, 1), (0, 2))
    sign = np.array([1.0, -1.0, -1.0, -1.0])  # i^(a + b)
    pairs = [(i, j) for i in range(4) for j in range(i, 4)]
    # the transforms of even monomials are even: the half plane's columns count twice, but nu_x = 0 and 1/2
    X = np.stack([rx[:, powers[i][0]] * rx[:, powers[j][0]] for i, j in pairs], 2) * band.twice[:, None]
    Y = np.stack([ry[:, powers[i][1]] * ry[:, powers[j][1]] for i, j in pairs], 1)
    # single precision, as the transfer function is: the sums of positive |p^|^-2 weights are
    # good to ~1e-6 relative, far below what an error bar needs, for half the memory traffic
    precision = inverse_power.dtype
    sums = np.einsum("gpy,gyp->gp", Y.astype(precision), np.matmul(inverse_power, X.astype(precision)))
    sums = sums.astype(float)
    V = np.empty((len(w_t), 4, 4))
    for p, (i, j) in enumerate(pairs):
        V[:, i, j] = V[:, j, i] = sign[i] * sign[j] * sigma2 * sums[:, p] / band.S**2
    return V


def _errors(table, V):
    """flux_err, e1_err, e2_err from the noise sums V (centroid held fixed)."""
    flux = np.asarray(table["flux"], float)
    e1, e2 = np.asarray(table["e1"], float), np.asarray(table["e2"], float)
    tr = flux * (np.asarray(table["j11"], float) + np.asarray(table["j22"], float))
    with np.errstate(invalid="ignore", divide="ignore"):
        v1 = ((1 - e1) ** 2 * V[:, 1, 1] - 2 * (1 - e1) * (1 + e1) * V[:, 1, 3] + (1 + e1) ** 2 * V[:, 3, 3]) / tr**2
        v2 = (4 * V[:, 2, 2] - 4 * e2 * (V[:, 2, 1] + V[:, 2, 3])
              + e2**2 * (V[:, 1, 1] + 2 * V[:, 1, 3] + V[:, 3, 3])) / tr**2
        table["flux_err"] = np.sqrt(V[:, 0, 0])
        table["e1_err"], table["e2_err"] = np.sqrt(v1), np.sqrt(v2)


def _assemble(table, x, y, w_t, S_all):
    """The table in input order; NaN in the measured columns of rows that could not be measured."""
    table["x_input"], table["y_input"] = x, y
    table["omega_t"] = w_t
    table["stamp"] = S_all
    bad = (np.asarray(table["flags"]) & _PIXEL_FLAGS) != 0
    if bad.any():
        keep = {"x_input", "y_input", "omega", "omega_t", "stamp", "flags", "n_iter"}
        for c in table.colnames:
            if c not in keep and table[c].dtype.kind == "f":
                table[c][bad] = np.nan
    table["flags"] = np.asarray(table["flags"], dtype=np.int64)
    return table
