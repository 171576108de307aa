"""Kernels of :func:`ksbcore.measure_deconvolved`: stamps, PSF transfer functions and
weighted moments summed in Fourier space (no checks: :mod:`ksbcore.exact` validates).

Why in Fourier space
    The intrinsic moments are the Gaussian-weighted sums of the deconvolved
    stamp ``d = F^-1[o^ / p^]`` (:mod:`ksbcore.exact`).  By Parseval,

    .. math::
        \\sum_m d[m]\\, (m_x - x_0)^p (m_y - y_0)^q\\, w(m - x_0)
        = \\frac{1}{S^2} \\sum_k \\frac{\\hat o[k]}{\\hat p[k]}\\,
          \\overline{\\hat A_p(\\nu_{k_x})}\\, \\overline{\\hat A_q(\\nu_{k_y})}

    with ``A_p(x) = x^p exp(-x^2 / 2 omega^2)`` (eq:w_Gaussian unnormalised,
    eq:iij_def) shifted to ``x_0``: ``A_p^(nu) = (i / 2 pi)^p d^p/dnu^p
    [sqrt(2 pi) omega exp(-2 pi^2 omega^2 nu^2)] e^{-2 pi i nu x_0}``.  The
    sampled weighted monomials equal their continuous transforms at the
    stamp's frequencies exactly when they are in the pixel band and inside
    the stamp -- the conditions :mod:`ksbcore.exact` already flags
    (``DECONVOLUTION_UNRESOLVED``).  So each galaxy costs one real FFT of its
    stamp and a product with its PSF's inverse transfer function; each
    centroid step (:func:`ksbcore.moment_kernels._newton_step`, the same
    Newton steps as :func:`ksbcore.measure_moments`) costs two small
    separable matrix products ``B_q (D) A_p^T`` -- no inverse FFT, no
    deconvolved image, no truncation of the weight at 5 omega.

Precision
    The stamps' FFTs and the products run in single precision
    (:data:`FFT_DTYPE`): the transfer function is normalised and the stamp
    values enter linearly, so the moments keep ~1e-7 relative precision
    times the deconvolution's gain at the band edge; the closed-form tests
    of ``tests/test_exact.py`` (moments to 1e-6, centroids to 1e-6 px) hold
    with it.  The noise sums run in single precision too (error bars to ~1e-7
    relative of the double-precision sums).
"""

import functools
import weakref

import numpy as np
import scipy.fft as sfft
from numpy.lib.stride_tricks import sliding_window_view

from . import flags as fl
from .moment_kernels import _RUNAWAY, _newton_step

__all__ = ["cut_stamps", "coarse_spectra", "field_cache", "deconvolved_spectra", "stamp_image", "Band", "stamp_band",
           "axis_profiles", "fourier_moments", "FFT_DTYPE", "ORDER"]

#: Complex dtype of the stamps' spectra and of the moment products (see Precision).
FFT_DTYPE = np.complex64
ORDER = 4  # sums up to 4th order: M[q, p], p, q = 0..4
#: Relative size of a weighted monomial's transform below which a frequency is left out (:class:`Band`).
BAND_EPSILON = 1e-10
#: Step (pixels) to which :func:`stamp_band` rounds the smallest weight width down, so
#: that calls share bands (a band at most ``BAND_OMEGA_STEP / omega`` wider per axis).
BAND_OMEGA_STEP = 1.0 / 64
_field_caches = weakref.WeakKeyDictionary()  # PSF field -> its cache (field_cache)


def cut_stamps(image, mask, variance, x, y, S):
    """S x S stamps about the nearest pixels (stamp index ``S//2`` is that pixel), in the
    dtype of ``image`` (:func:`stamp_image`); flags (``OFF_IMAGE``, ``EDGE``,
    ``NONFINITE``, ``MASKED``); those pixels ``(n, 2)``; each stamp's mean noise
    variance (None without ``variance``).

    One strided gather per stamp side; stamps that cross the edge are flagged
    and cut clipped into the image (their values are never used)."""
    ny, nx = image.shape
    flags = np.zeros(x.size, dtype=np.int64)
    with np.errstate(invalid="ignore"):
        on = np.isfinite(x) & np.isfinite(y) & (x >= -0.5) & (x < nx - 0.5) & (y >= -0.5) & (y < ny - 0.5)
    flags[~on] |= fl.OFF_IMAGE
    base = np.floor(np.stack([np.where(on, x, 0.0), np.where(on, y, 0.0)], -1) + 0.5).astype(np.intp)
    x0, y0 = base[:, 0] - S // 2, base[:, 1] - S // 2
    inside = on & (x0 >= 0) & (y0 >= 0) & (x0 + S <= nx) & (y0 + S <= ny)
    flags[on & ~inside] |= fl.EDGE
    sigma2 = None if variance is None else np.full(x.size, np.nan)
    if nx < S or ny < S:  # every stamp crosses the edge
        return np.zeros((x.size, S, S), image.dtype), flags, base, sigma2
    cx, cy = np.clip(x0, 0, nx - S), np.clip(y0, 0, ny - S)

    def gather(arr):
        return sliding_window_view(arr, (S, S))[cy, cx]

    stamps = gather(image)
    finite = np.isfinite(stamps).all((1, 2))
    flags[inside & ~finite] |= fl.NONFINITE
    if mask is not None:
        flags[inside & gather(mask).any((1, 2))] |= fl.MASKED
    if variance is not None:
        sigma2[:] = float(variance) if np.ndim(variance) == 0 else gather(variance).mean((1, 2))
    if not finite.all():
        stamps[~finite] = np.nan_to_num(stamps[~finite], nan=0.0, posinf=0.0, neginf=0.0)
    return stamps, flags, base, sigma2


def stamp_image(image):
    """The image in the precision of the FFTs (:data:`FFT_DTYPE`), converted once."""
    return np.asarray(image, dtype=np.float32 if FFT_DTYPE == np.complex64 else np.float64)


def field_cache(field):
    """A dict kept with a PSF field object while it lives (transfer functions, g^2, limits)."""
    return _field_caches.setdefault(field, {})


def coarse_spectra(images, oversampling, band, cache=None):
    """Transforms ``p^(nu)`` of oversampled PSF images ``(T, M, M)`` (centre index ``M//2``,
    sample spacing ``1/N`` px) at the frequencies of a stamp's :class:`Band`,
    ``(T, rows, cols)`` (cycles/px: ``band.nu_y``, ``band.nu_x``).

    Two DFT matrix products on the band only (no FFT of a padded fine grid), the
    shorter axis of the half plane (``cols``) first; kept in ``cache`` (a dict, e.g.
    :func:`field_cache`) per stamp side and band.
    """
    cache = {} if cache is None else cache
    key = ("coarse", band.S, band.rows.size, band.cols)
    if key not in cache:
        N, M = int(oversampling), images.shape[-1]
        u = (np.arange(M) - M // 2) / N  # sample offsets from the centre, px
        ey = np.exp(-2j * np.pi * band.nu_y[:, None] * u[None, :])  # (rows, M)
        ex = np.exp(-2j * np.pi * u[:, None] * band.nu_x[None, :])  # (M, cols)
        # the images are real: images @ (ex.real + i ex.imag) in two real products
        right = np.matmul(images, ex.real) + 1j * np.matmul(images, ex.imag)  # (T, M, cols)
        cache[key] = np.matmul(ey, right)
    return cache[key]


def axis_profiles(nu, omega, order=ORDER):
    """Real factors ``r_p(nu)`` of the transforms ``i^p r_p`` of ``x^p exp(-x^2 / 2 omega^2)``
    (eq:w_Gaussian unnormalised), ``p = 0..order``: ``r_p = (2 pi)^-p d^p/dnu^p [sqrt(2 pi) omega
    exp(-c nu^2)]``, ``c = 2 pi^2 omega^2``; ``(G, order + 1, len(nu))`` for ``G`` widths ``omega``.

    The derivatives of ``exp(-c nu^2)`` are ``H_p(nu) exp(-c nu^2)`` with the (Hermite)
    polynomials ``H_0 = 1``, ``H_1 = -2 c nu``, ``H_(p+1) = -2 c (nu H_p + p H_(p-1))``: the one
    definition of the weight's profiles, to 4th order for the moments (:func:`fourier_moments`)
    and to 6th for the noise bias (:func:`ksbcore.noise_bias.axis_transforms`)."""
    omega = np.atleast_1d(np.asarray(omega, float))
    c = (2 * np.pi**2 * omega**2)[:, None]
    v = np.asarray(nu, float)[None, :]
    g = np.sqrt(2 * np.pi) * omega[:, None] * np.exp(-c * v * v)
    out = np.empty((omega.size, order + 1, v.shape[1]))
    out[:, 0] = g
    previous, h = np.ones_like(g), -2 * c * v
    for p in range(1, order + 1):
        if p > 1:
            previous, h = h, -2 * c * (v * h + (p - 1) * previous)
        out[:, p] = h * g / (2 * np.pi) ** p
    return out


def _axis_factors(nu, omega):
    """``(i/2 pi)^p d^p/dnu^p [sqrt(2 pi) omega exp(-2 pi^2 omega^2 nu^2)]``, p = 0..4:
    the transforms of ``x^p exp(-x^2 / 2 omega^2)``; (G, 5, len(nu)) complex."""
    return axis_profiles(nu, omega) * (1j ** np.arange(ORDER + 1))[:, None]


#: ``Re((-i)^(p + q) Z)`` as ``Re(Z) a + Im(Z) b`` for the (q, p) sums of :func:`fourier_moments`.
_POWER = np.add.outer(np.arange(ORDER + 1), np.arange(ORDER + 1)) % 4
_RE_FACTOR = np.array([1.0, 0.0, -1.0, 0.0])[_POWER]
_IM_FACTOR = np.array([0.0, 1.0, 0.0, -1.0])[_POWER]


def _phase(x0, nu, dtype):
    """``exp(2 pi i nu x0)``, (n, len(nu)), in ``dtype`` (the angles in double precision)."""
    angle = 2 * np.pi * x0[:, None] * nu[None, :]
    out = np.empty(angle.shape, dtype)
    out.real, out.imag = np.cos(angle), np.sin(angle)
    return out


class Band:
    """The frequencies of an S-px stamp's real FFT that weights of width ``>= omega_min`` see.

    Where every weighted monomial's transform ``|A_p(nu)|`` (p <= 4) is below
    :data:`BAND_EPSILON` of its peak, the frequency is left out of the
    deconvolution and of the sums: for ``omega = 3`` px about half the stamp's
    frequencies (the moments change by < 1e-9 relative; single precision
    rounds at 1e-7).  Attributes: ``S``, ``rows`` (indices into ``fftfreq(S)``),
    ``cols`` (the first ``cols`` of ``rfftfreq(S)``), ``nu_y``, ``nu_x`` (cycles/px),
    ``twice`` (2 for the columns whose mirror the half plane leaves out, else 1).
    """

    def __init__(self, S, omega_min):
        self.S = int(S)
        nu_y, nu_x = np.fft.fftfreq(self.S), np.fft.rfftfreq(self.S)
        fine = np.linspace(0.0, 1.0, 401)  # the peaks, to ~1% (they only scale BAND_EPSILON)
        w = np.array([float(omega_min)])
        peak = np.abs(_axis_factors(fine, w)[0]).max(1)  # per power p

        def seen(nu):
            return (np.abs(_axis_factors(np.abs(nu), w)[0]) > BAND_EPSILON * peak[:, None]).any(0)

        self.rows = np.flatnonzero(seen(nu_y))
        self.cols = int(np.flatnonzero(seen(nu_x)).max()) + 1
        self.nu_y, self.nu_x = nu_y[self.rows], nu_x[:self.cols]
        k = np.arange(self.cols)
        self.twice = np.where((k == 0) | (2 * k == self.S), 1.0, 2.0)
        for arr in (self.rows, self.nu_y, self.nu_x, self.twice):  # shared between calls (stamp_band)
            arr.setflags(write=False)


def stamp_band(S, omega_min):
    """The :class:`Band` of an S-px stamp for weights of width ``>= omega_min`` (pixels),
    built once per process for ``omega_min`` rounded down to :data:`BAND_OMEGA_STEP`
    (a band depends on the stamp and the weight only, like an FFT plan; a wider band
    keeps every frequency a narrower one does).  Treat it as read-only."""
    rounded = np.floor(float(omega_min) / BAND_OMEGA_STEP) * BAND_OMEGA_STEP
    return _band(int(S), float(rounded) if rounded > 0 else float(omega_min))


@functools.lru_cache(maxsize=1024)
def _band(S, omega_min):
    return Band(S, omega_min)


def fourier_moments(spectra, band, u, v, omega, *, max_iter, tol):
    """Centroids and weighted sums of deconvolved stamps given by their spectra.

    Parameters
    ----------
    spectra : (G, rows, cols) complex
        ``o^ / p^`` of each stamp on its :class:`Band`.
    band : Band
    u, v : (G,) float
        Starting centroids in stamp pixels (index ``S//2`` is the stamp's centre pixel).
    omega : (G,) float
        Weight widths, pixels (``>= band``'s ``omega_min``).

    Returns
    -------
    u0, v0, M, flags, n_iter
        Centroids (stamp pixels), ``M[n, q, p] = sum dy^q dx^p w d`` (unnormalised
        weight, the layout of :func:`ksbcore.moment_kernels.measure_all`), flags
        (``NONPOSITIVE_FLUX``, ``CENTROID_NOT_CONVERGED``, ``CENTROID_SHIFT``) and
        Newton steps made, as :func:`ksbcore.measure_moments` iterates them.
    """
    G = u.size
    # the weights' transforms are i^p r_p (real r_p, axis_profiles): the products run on the
    # real profiles laid out (G, 5, rows) and (G, cols, 5) for contiguous operands, and the
    # conjugated phase (-i)^(p + q) is applied to the (5, 5) sums at the end
    rx = np.swapaxes(axis_profiles(band.nu_x, omega) * band.twice, 1, 2).astype(spectra.real.dtype)
    ry = axis_profiles(band.nu_y, omega).astype(spectra.real.dtype)
    u0, v0 = u.astype(float), v.astype(float)
    M = np.full((G, ORDER + 1, ORDER + 1), np.nan)
    flags = np.zeros(G, dtype=np.int64)
    n_iter = np.zeros(G, dtype=np.int64)
    norm = 1.0 / band.S**2
    re_factor, im_factor = _RE_FACTOR * norm, _IM_FACTOR * norm

    def sums(a):
        # conj(e^{-2 pi i nu x0}) = e^{+2 pi i nu x0}
        every = a.size == G
        left = (ry if every else ry[a]) * _phase(v0[a], band.nu_y, spectra.dtype)[:, None, :]  # (n, 5, rows)
        right = (rx if every else rx[a]) * _phase(u0[a], band.nu_x, spectra.dtype)[:, :, None]  # (n, cols, 5)
        Z = np.matmul(np.matmul(left, spectra if every else spectra[a]), right)
        M[a] = Z.real * re_factor + Z.imag * im_factor
        return M[a]

    # Every pass sums to 4th order: the objects that stop there need them, and the
    # step (ksbcore.moment_kernels._newton_step) is the same second-order step as with
    # the 3rd-order sums measure_moments' first pass takes.
    active = np.arange(G)
    for iteration in range(max_iter + 1):
        a = active
        sx, sy, length, ok = _newton_step(sums(a), omega[a])
        flags[a[~ok]] |= fl.NONPOSITIVE_FLUX
        moving = ok & (length >= tol)
        if iteration == max_iter:
            flags[a[moving]] |= fl.CENTROID_NOT_CONVERGED
            moving[:] = False
        nu_, nv_ = u0[a] + sx, v0[a] + sy
        far = moving & (np.hypot(nu_ - u[a], nv_ - v[a]) > _RUNAWAY * omega[a])
        flags[a[far]] |= fl.CENTROID_SHIFT | fl.CENTROID_NOT_CONVERGED
        moving &= ~far
        u0[a[moving]], v0[a[moving]] = nu_[moving], nv_[moving]
        n_iter[a[moving]] += 1
        active = a[moving]
        if not active.size:
            break
    return u0, v0, M, flags, n_iter


def deconvolved_spectra(stamps, inverse_otf, band):
    """``o^ / p^`` of stamps (G, S, S) on the band, ``inverse_otf`` (G or 1, rows, cols):
    a batched real FFT in the stamps' precision (one worker: the pipeline
    parallelises over chips), along x first, so that the FFTs along y run on the
    band's columns only."""
    spectra = sfft.rfft(stamps, axis=-1, workers=1)
    if band.cols < spectra.shape[-1]:
        spectra = spectra[..., :band.cols]
    spectra = sfft.fft(spectra, axis=-2, workers=1, overwrite_x=True)
    if band.rows.size < band.S:
        spectra = spectra[:, band.rows]
    spectra *= inverse_otf
    return spectra
