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
    whole).  So each galaxy costs one FFT of its stamp, a division by the
    PSF's transfer function on the pixel band, one inverse FFT, and then
    :func:`ksbcore.measure_moments` with ``omega_t`` on the deconvolved stamps
    (its centroid iteration, separable weights and flags).  The result is a
    ``measure_moments`` table at ``omega = omega_t``, already corrected for
    the PSF: :func:`ksbcore.correct` with ``stages="d"`` (camera) and
    :func:`ksbcore.shear` take it unchanged.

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
import scipy.fft as sfft

from . import arguments
from . import flags as fl
from .epsf import PixelPSFField
from .errors import DataError
from .moments import _as_image, _as_mask, _as_omega, _as_positions, _as_variance, measure_moments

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


def psf_radius2(psf_image, oversampling):
    """``g^2`` (pixels^2) of an oversampled PSF: its Gaussian-weighted moments at
    omega* = 2 px inverted as for a Gaussian, ``P = (J^-1 - omega*^-2 I)^-1``,
    ``g^2 = (P_11 + P_22)/2`` (eq:pij_decomp; the improved chain's ``g``)."""
    psf = np.asarray(psf_image, float)
    M = psf.shape[-1]
    N = oversampling
    t = measure_moments(psf, [M // 2], [M // 2], OMEGA_STAR * N)
    J = np.array([[t["j11"][0], t["j12"][0]], [t["j12"][0], t["j22"][0]]]) / N**2
    P = np.linalg.inv(np.linalg.inv(J) - np.eye(2) / OMEGA_STAR**2)
    return 0.5 * (P[0, 0] + P[1, 1])


def _weighted_monomial_ft(nu_x, nu_y, omega, powers):
    """Fourier transforms of ``x^a y^b w_omega`` (eq:w_Gaussian), unit-integral ``w``:
    ``(i/2 pi)^(a+b) d^a/dnu_x^a d^b/dnu_y^b exp(-2 pi^2 omega^2 nu^2)``."""
    c = 2 * np.pi**2 * omega**2

    def axis(nu, n):
        # n-th derivative of exp(-c nu^2) over exp(-c nu^2): Hermite polynomials
        if n == 0:
            return 1.0
        if n == 1:
            h = -2 * c * nu
        elif n == 2:
            h = 4 * c**2 * nu**2 - 2 * c
        else:  # n == 4
            nu2 = nu**2
            h = 16 * c**4 * nu2**2 - 48 * c**3 * nu2 + 12 * c**2
        return h * (1j / (2 * np.pi)) ** n

    g = np.exp(-c * (nu_x**2 + nu_y**2))
    return [axis(nu_x, a) * axis(nu_y, b) * g for a, b in powers]


class _Transfer:
    """A PSF's transfer function on stamps of side S: coarse band per position, out-of-band limit."""

    def __init__(self, psf, oversampling):
        self.N = int(oversampling)
        if isinstance(psf, PixelPSFField):
            self.field = psf
            if psf.oversampling != self.N:
                raise DataError(f"oversampling={self.N} but the PSF model has {psf.oversampling}")
            self.images = psf.terms_images
        else:
            self.field = None
            arr = np.asarray(psf, dtype=float)
            if arr.ndim != 2 or arr.shape[0] != arr.shape[1] or arr.shape[0] % self.N or arr.shape[0] % 2:
                raise DataError(f"psf_image: must be a square 2-D array with an even side divisible by "
                                f"oversampling={self.N}, got shape {arr.shape}")
            if not (np.all(np.isfinite(arr)) and arr.sum() > 0):
                raise DataError("psf_image: must be finite with a positive sum")
            self.images = arr[None]
        self.side = self.images.shape[-1] // self.N  # pixels
        self._cache = {}
        centre = self.images.sum(0)
        self.g2 = psf_radius2(centre / centre.sum(), self.N) if self.field is None else None

    def spectra(self, S):
        """(T, S, S) coarse-band transforms of the term images padded to S px, and the fine ones."""
        if S not in self._cache:
            pad = (self.N * S - self.images.shape[-1]) // 2
            fine = np.fft.fft2(np.fft.ifftshift(np.pad(self.images, ((0, 0), (pad, pad), (pad, pad))),
                                                axes=(-2, -1)))
            band = np.r_[0:S // 2, self.N * S - S // 2:self.N * S]
            self._cache[S] = (fine[:, band][:, :, band], fine)
        return self._cache[S]

    def coarse(self, S, x, y):
        """Normalised transfer function ``p^`` on the half pixel band of real FFTs,
        ``(n, S, S//2 + 1)`` at the positions (``(1, S, S//2 + 1)`` for one PSF image)."""
        coarse, _ = self.spectra(S)
        coarse = coarse[..., : S // 2 + 1]
        if self.field is None:
            return coarse[:1] / coarse[0, 0, 0].real
        L = self.field._basis(x, y)
        otf = np.einsum("kt,tyx->kyx", L, coarse, optimize=True)
        return otf / otf[:, :1, :1].real

    def min_omega(self):
        """Smallest omega_t whose fourth-order kernel ``(x^4 w)^ / p^`` keeps all but
        :data:`OUT_OF_BAND_TOLERANCE` of its weight inside the pixel band (the PSF at
        the chip centre, on its own grid; bisection, to 0.01 px)."""
        if "min_omega" not in self._cache:
            _, fine = self.spectra(self.side)
            otf = fine.sum(0)
            otf = otf / otf[0, 0].real
            nu = np.fft.fftfreq(self.N * self.side, d=1.0 / self.N)
            NX, NY = np.meshgrid(nu, nu)
            good = np.abs(otf) > OTF_FLOOR
            inv = np.where(good, 1.0 / np.where(good, np.abs(otf), 1.0), 0.0)
            out = (np.abs(NX) >= 0.5) | (np.abs(NY) >= 0.5)

            def leaks(w):
                k = np.abs(_weighted_monomial_ft(NX, NY, w, [(4, 0)])[0]) * inv
                return k[out].sum() > OUT_OF_BAND_TOLERANCE * k.sum()

            lo, hi = 0.3, 20.0
            if leaks(hi):
                self._cache["min_omega"] = np.inf
            else:
                while hi - lo > 0.01:
                    mid = 0.5 * (lo + hi)
                    lo, hi = (mid, hi) if leaks(mid) else (lo, mid)
                self._cache["min_omega"] = hi
        return self._cache["min_omega"]


def measure_deconvolved(image, x, y, omega, psf_image, *, oversampling=4, variance=None, mask=None,
                        omega_t=None, stamp_size=None):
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

    Returns
    -------
    astropy.table.Table
        One row per input, in order: the columns of
        :func:`ksbcore.measure_moments` at ``omega = omega_t`` (``x, y`` the
        intrinsic weighted centroid, ``x_input, y_input``, ``flux``, ``j11 ...
        j2222``, ``d2, e1, e2, lam, mu1, mu2, nu1, nu2``, ``n_iter``,
        ``flags``), plus ``omega_t`` and ``stamp`` (its side, px), and with
        ``variance`` ``flux_err, e1_err, e2_err``.  ``flags`` adds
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
        omega = _as_omega(omega, G)
        g2 = transfer.g2
        if g2 is None:
            ny, nx = transfer.field.shape
            g2 = psf_radius2(transfer.field.evaluate([(nx - 1) / 2], [(ny - 1) / 2])[0], transfer.N)
        w_t = np.sqrt(omega**2 + g2)
    else:
        w_t = _as_omega(omega_t, G)
    if stamp_size is None:
        S_all = np.maximum(8 * np.ceil(AUTO_STAMP_OMEGA * w_t / 8), 8 * np.ceil(transfer.side / 8)).astype(int)
    else:
        S_all = np.full(G, int(stamp_size))
        if S_all[0] < transfer.side or S_all[0] % 2:
            raise DataError(f"stamp_size: must be even and at least the PSF's side ({transfer.side} px), "
                            f"got {stamp_size}")
    # Deconvolve per stamp side; measure every deconvolved stamp in one mosaic of
    # tiles of the largest side (zero-padded: the weight is cut at 5 omega_t anyway).
    T = int(S_all.max())
    cols = int(np.ceil(np.sqrt(G)))
    rows = int(np.ceil(G / cols))
    tiles = np.zeros((rows * cols, T, T))
    flags = np.zeros(G, dtype=np.int64)
    base = np.zeros((G, 2), dtype=int)
    groups = []
    for S in np.unique(S_all):
        idx = np.flatnonzero(S_all == S)
        S = int(S)
        stamps, flags[idx], base[idx], yi, xi = _cut_stamps(image, mask, x[idx], y[idx], S)
        off = flags[idx] & fl.OFF_IMAGE
        otf = transfer.coarse(S, np.where(off, 0.0, x[idx]), np.where(off, 0.0, y[idx]))
        good = np.abs(otf) > OTF_FLOOR
        inv = np.where(good, 1.0 / np.where(good, otf, 1.0), 0.0)
        lo = (T - S) // 2
        tiles[idx, lo:lo + S, lo:lo + S] = np.fft.fftshift(sfft.irfft2(sfft.rfft2(stamps) * inv, s=(S, S)),
                                                           axes=(-2, -1))
        sigma2 = None
        if variance is not None:
            sigma2 = np.full(idx.size, float(variance)) if np.ndim(variance) == 0 else variance[yi, xi].mean((1, 2))
        groups.append((idx, S, otf, sigma2))
    mosaic = tiles.reshape(rows, cols, T, T).transpose(0, 2, 1, 3).reshape(rows * T, cols * T)
    tx, ty = (np.arange(G) % cols) * T + T // 2, (np.arange(G) // cols) * T + T // 2
    dx, dy = np.where(np.isfinite(x), x - base[:, 0], 0.0), np.where(np.isfinite(y), y - base[:, 1], 0.0)
    table = measure_moments(mosaic, tx + dx, ty + dy, w_t)
    table["x"] = table["x"] - tx + base[:, 0]
    table["y"] = table["y"] - ty + base[:, 1]
    # the mosaic's tiles are whole (no EDGE); a stamp that could not be cut has no moments to flag
    flags |= np.where(flags & _PIXEL_FLAGS, 0, np.asarray(table["flags"]) & ~fl.EDGE)
    unresolved = (S_all < MIN_STAMP_OMEGA * w_t) | (w_t < transfer.min_omega())
    table["flags"] = flags | np.where(unresolved, fl.DECONVOLUTION_UNRESOLVED, 0)
    if variance is not None:
        V = np.empty((G, 4, 4))
        for idx, S, otf, sigma2 in groups:
            V[idx] = _noise_sums(otf, w_t[idx], sigma2, S)
        _errors(table, V)
    return _assemble(table, x, y, w_t, S_all)



def _cut_stamps(image, mask, x, y, S):
    """S x S stamps in wrapped offset order about the nearest pixels, and pixel flags."""
    ny, nx = image.shape
    flags = np.zeros(x.size, dtype=np.int64)
    with np.errstate(invalid="ignore"):
        on = np.isfinite(x) & np.isfinite(y) & (x >= -0.5) & (x < nx - 0.5) & (y >= -0.5) & (y < ny - 0.5)
    flags[~on] |= fl.OFF_IMAGE
    base = np.floor(np.stack([np.where(on, x, 0.0), np.where(on, y, 0.0)], -1) + 0.5).astype(int)
    offs = np.fft.fftfreq(S, d=1.0 / S).astype(int)
    xs, ys = base[:, 0, None] + offs, base[:, 1, None] + offs
    inside = (xs.min(1) >= 0) & (xs.max(1) < nx) & (ys.min(1) >= 0) & (ys.max(1) < ny)
    flags[on & ~inside] |= fl.EDGE
    yi, xi = np.clip(ys, 0, ny - 1)[:, :, None], np.clip(xs, 0, nx - 1)[:, None, :]
    stamps = image[yi, xi].astype(float)
    finite = np.isfinite(stamps)
    flags[on & ~finite.all((1, 2))] |= fl.NONFINITE
    if mask is not None:
        flags[on & mask[yi, xi].any((1, 2))] |= fl.MASKED
    return np.where(finite, stamps, 0.0), flags, base, yi, xi


def _noise_sums(otf, w_t, sigma2, S):
    """cov(I_f, I_g) of the weighted sums of 1, x^2, xy, y^2 through the deconvolved kernels (Parseval)."""
    NX, NY = np.meshgrid(np.fft.rfftfreq(S), np.fft.fftfreq(S))  # the half plane of real FFTs
    # the transforms of even monomials are even: the other half counts twice, but for nu_x = 0 and 1/2
    twice = np.r_[1.0, np.full(S // 2 - 1, 2.0), 1.0]
    inv2 = np.where(np.abs(otf) > OTF_FLOOR, 1.0 / np.maximum(np.abs(otf), OTF_FLOOR) ** 2, 0.0) * twice
    inv2 = np.broadcast_to(inv2, (len(w_t),) + inv2.shape[1:])
    V = np.empty((len(w_t), 4, 4))
    for start in range(0, len(w_t), 64):  # chunks bound the memory: 4 (S, S) transforms per galaxy
        k = slice(start, start + 64)
        w = w_t[k, None, None]
        F = np.stack(_weighted_monomial_ft(NX[None], NY[None], w, [(0, 0), (2, 0), (1, 1), (0, 2)]), 1)
        V[k] = sigma2[k, None, None] * np.einsum("kayx,kbyx,kyx->kab", F, F.conj(), inv2[k],
                                                 optimize=True).real / S**2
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
    keep = {"x_input", "y_input", "omega", "omega_t", "stamp", "flags", "n_iter"}
    for c in table.colnames:
        if c not in keep and table[c].dtype.kind == "f":
            table[c] = np.where(bad, np.nan, table[c])
    table["flags"] = np.asarray(table["flags"], dtype=np.int64)
    return table
