"""Exact PSF correction of Gaussian-weighted moments with a deconvolved weight.

Why
    RRG's isotropic correction (eq:jij_icorrection, and its fourth-order
    counterpart in :mod:`ksbcore.correct`) is exact because, for a Gaussian
    PSF ``p`` of radius ``g``, the weight seen by the intrinsic galaxy is again a
    Gaussian: ``(w_omega * p) = w_{omega_g}`` with ``omega_g^2 = omega^2 + g^2``
    (eq:omega_g).  The WFPC2 PSF is not Gaussian (a core of ~1 px, Airy rings,
    spikes): its weighted moments depend on the weight (section
    "shortcomings"), and with it the chain's multiplicative shear bias is
    +6% to +15% for small galaxies (1 < d' < 1.5 px) and -2% to -7% for large
    ones, depending on size and profile, while the same chain on Gaussian PSFs
    of the same size and shape is unbiased to <= 0.3%
    (``validation/shear_recovery.py`` and its ``--control`` run; results in
    ``validation/results/``).  No single
    ``g`` fixes this; measuring the stars at each galaxy's own omega moves the
    large-galaxy bias to +2% to +6%.

What
    Choose the measurement kernel so that the identity holds exactly for the
    actual PSF.  The weighted moment of the observed image ``o = i * p`` with a
    kernel ``K`` is

    .. math::
        \\int o(\\theta) K(\\theta - x_0)\\, d\\theta
        = \\int i(\\theta') (K \\star p)(\\theta' - x_0)\\, d\\theta',
        \\qquad (K \\star p)(\\theta') = \\int K(\\theta' + u)\\, p(u)\\, du,

    so ``K`` with ``K * p = f w_{omega_t}`` (``f`` a monomial of the moment,
    ``w`` eq:w_Gaussian) measures the *intrinsic* galaxy's moments with the
    Gaussian weight of width ``omega_t`` -- for any PSF.  In Fourier space
    ``K^ = (f w)^ / conj(p^)``; it exists wherever ``(f w)^`` is non-negligible,
    i.e. for ``omega_t`` larger than the PSF core (``omega_t = omega_g`` of the
    chain, >= 2.2 px, is comfortably so: the PSF's transfer function is
    non-zero up to the diffraction cut-off, ~1.4 cycles/px at 800 nm).  For a
    Gaussian PSF, ``K`` is ``f`` times a Gaussian of width ``omega``: RRG's
    weight, and the moments are those of :func:`ksbcore.correct.correct`
    (stages a and i together) without the first-order expansion in ``e^p``.
    The anisotropy and the odd (coma) part of the PSF are removed exactly, too.

    The result is a moments table like ``measure_moments``'s, at
    ``omega = omega_t``: the camera correction (stage d of
    :func:`ksbcore.correct.correct_stages`, with ``stages="d"``) and
    :func:`ksbcore.shear.shear` apply unchanged, with ``G`` exact for these
    moments (eq:epsilon_gamma).

The PSF
    ``p`` must be the *effective* PSF (optics, pixel response, charge
    diffusion, camera distortion) sampled finer than the pixels: WFPC2 star
    images are undersampled.  Stars at a regular grid of sub-pixel phases
    interlace into such an image exactly (:func:`interlace_stars`); any other
    oversampled PSF image (a model, an ePSF fit to stars at random phases) can
    be given directly.  The measured sums are sums over pixels, which equal the
    integrals above up to aliasing; averaged over random sub-pixel positions
    of the galaxies the aliasing vanishes (the mean of a sampled sum over a
    uniform phase is the integral).

Accuracy (``validation/shear_recovery.py``: noiseless GalSim exponential and
de Vaucouleurs rings in the WFPC2 optical PSF at four chip positions / focus
values, |e^p| up to 0.22, 4 x 4 interlaced star phases)
    |m| <= 0.04% for d' > 1.5 px and <= 0.16% for 1 < d' < 1.5 px,
    |alpha| <= 1e-4, |c| < 1e-5; with the camera distortion of a chip edge
    (kappa ~ 0.012) folded in, |m| <= 0.24%.  About 5 ms per galaxy with
    96-px stamps (``measure_moments``: 0.06 ms).

Noise
    ``K`` has more high-frequency power than the plain Gaussian weight, so the
    pixel noise of the moments grows; this is not propagated (no ``e1_err``).

Conventions: :mod:`ksbcore.conventions` (pixels 0-based, ``(x, y)`` order,
``image[y, x]``).
"""

import itertools

import numpy as np
from astropy.table import Table

from . import flags as fl
from .errors import DataError
from .shapes import is_positive_definite, shape_columns
from .tensors import quad_columns, quartic_columns

__all__ = ["interlace_stars", "DeconvolvedWeight", "deconvolved_moments"]

_CENTROID = ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2))
_QUARTIC = ((4, 0), (3, 1), (2, 2), (1, 3), (0, 4))
#: Relative threshold below which the PSF's transfer function is treated as zero.
OTF_FLOOR = 1e-8
#: Largest fraction of a kernel's spectrum beyond 1/2 cycle/px for which the
#: aliases are neglected (kernel values exact to that level, and ~10x faster).
ALIAS_TOLERANCE = 1e-6


def interlace_stars(stamps, phases, oversampling):
    """Oversampled effective PSF from stars on a regular grid of sub-pixel phases.

    Parameters
    ----------
    stamps : sequence of (S, S) arrays
        Star images, ``stamp[y, x]``, the star centred at
        ``(S//2 + a, S//2 + b)`` (pixels, (x, y) order) for its phase ``(a, b)``.
    phases : (N^2, 2) array_like
        ``(a, b)`` of each stamp; together they must be every
        ``(k/N, l/N)``, ``k, l = 0 .. N - 1`` (pixels).
    oversampling : int
        ``N``.

    Returns
    -------
    (N S, N S) ndarray
        Samples of the effective PSF at ``((n - N S//2)/N)`` px from its centre
        (index ``[N S//2, N S//2]`` is the centre), normalised to unit integral
        (``sum / N^2 = 1``).
    """
    N = int(oversampling)
    stamps = [np.asarray(s, dtype=float) for s in stamps]
    S = stamps[0].shape[0]
    if any(s.shape != (S, S) for s in stamps):
        msg = "interlace_stars: every stamp must be square and of the same size"
        raise DataError(msg)
    k = np.rint(np.asarray(phases, dtype=float) * N).astype(int)
    if k.shape != (N * N, 2) or not np.allclose(np.asarray(phases, float) * N, k, atol=1e-9) \
            or len({tuple(v) for v in k % N}) != N * N:
        msg = f"interlace_stars: phases must be the {N * N} points (k/{N}, l/{N}), k, l = 0..{N - 1}"
        raise DataError(msg)
    M = N * S
    fine = np.zeros((M, M))
    offset = np.arange(S) - S // 2
    for stamp, (ka, kb) in zip(stamps, k):
        # pixel x samples the PSF at x - S//2 - ka/N, i.e. fine index N (x - S//2) - ka
        nx = (N * offset - ka + M // 2) % M
        ny = (N * offset - kb + M // 2) % M
        fine[np.ix_(ny, nx)] = stamp
    return fine / (fine.sum() / N**2)


class DeconvolvedWeight:
    """Measurement kernels ``K_f`` with ``K_f * p = f w_{omega_t}`` for one PSF.

    Parameters
    ----------
    psf : (M, M) array
        Oversampled effective PSF, centre at index ``[M//2, M//2]``, sample
        spacing ``1/oversampling`` px (e.g. from :func:`interlace_stars`).
    oversampling : int
        Samples per pixel, ``N``; ``M`` must be a multiple of ``N``.  The
        stamps measured are ``S = M/N`` pixels wide.
    omega_t : float
        Target Gaussian weight width of the intrinsic moments, pixels.
    size : int, optional
        Stamp side, pixels, if larger than ``M/N`` (the PSF is zero-padded).
        The fourth-order kernels need ``size >~ 12 omega_t``: they reach
        ``r ~ 5 omega_t`` and are periodic over the stamp.
    phi : (2, 2) array, optional
        Camera distortion matrix (eq:phi_def) at these galaxies.  The PSF is
        then the one *observed* (stars through the camera), and the moments
        returned are those of the undistorted galaxy: the observed image is
        ``camera(i) * p`` (the camera acts after the optics, so the stars carry
        it), and ``int i f w = int camera(i)(x) f(A^-1 x) w(A^-1 x) dx / det A``
        with ``A = I + phi`` -- exact to all orders in ``phi`` for a locally
        linear camera, replacing stage d (whose fourth-order part needs a
        closure of the sixth moments that is exact only for Gaussians).

    Notes
    -----
    The kernels are kept as the discrete Fourier transforms of their samples
    on the fine grid; :meth:`at_pixels` shifts them to a sub-pixel centre
    exactly (Fourier shift) and samples them at the pixels.
    """

    def __init__(self, psf, oversampling, omega_t, size=None, phi=None):
        psf = np.asarray(psf, dtype=float)
        N = int(oversampling)
        M = psf.shape[0]
        if psf.ndim != 2 or psf.shape != (M, M) or M % N or M % 2:
            msg = f"psf must be a square array with an even side divisible by oversampling={N}, got {psf.shape}"
            raise DataError(msg)
        if size is not None and int(size) * N > M:
            # Zero-pad the PSF about its centre: larger stamps for wide weights.
            pad = int(size) * N - M
            if pad % 2:
                msg = f"size must keep the padding even: {size} px with psf side {M} / {N}"
                raise DataError(msg)
            psf = np.pad(psf, pad // 2)
            M = psf.shape[0]
        if not (np.isfinite(omega_t) and omega_t > 0):
            msg = f"omega_t must be positive and finite (pixels), got {omega_t!r}"
            raise DataError(msg)
        self.N, self.M, self.S, self.omega_t = N, M, M // N, float(omega_t)
        #: Local camera map A = I + phi from true to observed offsets (eq:phi_def).
        self.jacobian = np.eye(2) if phi is None else np.eye(2) + np.asarray(phi, dtype=float).reshape(2, 2)
        h = 1.0 / N
        psf = np.fft.ifftshift(psf / (psf.sum() * h * h))  # origin to index 0
        u = np.fft.fftfreq(M, d=1.0 / M) * h  # sample positions, wrapped, px
        Xo, Yo = np.meshgrid(u, u)
        # Observed offsets (Xo, Yo) are A times the true ones: the target is the
        # weight and monomials of the true offsets, A^-1 (Xo, Yo).
        Ai = np.linalg.inv(self.jacobian)
        X = Ai[0, 0] * Xo + Ai[0, 1] * Yo
        Y = Ai[1, 0] * Xo + Ai[1, 1] * Yo
        W = np.exp(-(X**2 + Y**2) / (2 * omega_t**2)) / (2 * np.pi * omega_t**2)
        otf = np.fft.fft2(psf)
        good = np.abs(otf) > OTF_FLOOR * np.abs(otf).max()
        denom = np.where(good, np.conj(otf), 1.0) * h * h
        self._khat = {}
        for a, b in _CENTROID + _QUARTIC:
            target = np.fft.fft2(X**a * Y**b * W)
            self._khat[a, b] = np.where(good, target / denom, 0.0)
        # Sampled at the pixels, a kernel only needs its spectrum folded over
        # the aliases |nu| >= 1/2 cycle/px; for omega_t >~ 2 px they carry
        # nothing (exp(-2 pi^2 omega_t^2 / 4) < 1e-8) and the central block
        # alone is exact; otherwise every alias is kept (slower).
        centre = np.r_[0:self.S // 2, M - self.S // 2:M]
        band = np.zeros((M, M), dtype=bool)
        band[np.ix_(centre, centre)] = True
        self.out_of_band = max(float(np.abs(k[~band]).sum() / np.abs(k).sum()) for k in self._khat.values())
        self._central = {pw: k[np.ix_(centre, centre)] for pw, k in self._khat.items()}
        self._kfold = {pw: k.reshape(N, self.S, N, self.S).transpose(2, 0, 1, 3).reshape(N, -1)
                       for pw, k in self._khat.items()}
        self.freq = np.fft.fftfreq(M, d=h)  # cycles per pixel

    def at_pixels(self, powers, delta):
        """Kernels at the pixels of a stamp around a sub-pixel centre.

        Parameters
        ----------
        powers : sequence of (a, b)
            Monomials ``x^a y^b``.
        delta : (G, 2) array
            Centre minus its nearest pixel, pixels, per galaxy.

        Returns
        -------
        (G, len(powers), S, S) array
            ``K(m - delta)`` for pixel offsets ``m`` in wrapped order (index
            ``j`` is offset ``j`` for ``j < S/2`` and ``j - S`` above).
        """
        delta = np.atleast_2d(np.asarray(delta, dtype=float))
        N, S = self.N, self.S
        out = np.empty((len(delta), len(powers), S, S))
        if self.out_of_band < ALIAS_TOLERANCE:
            nu = np.fft.fftfreq(S)  # cycles/px of the coarse spectrum
            bx = np.exp(-2j * np.pi * nu[None, :] * delta[:, :1])
            by = np.exp(-2j * np.pi * nu[None, :] * delta[:, 1:])
            shift = by[:, :, None] * bx[:, None, :]
            for p, pw in enumerate(powers):
                out[:, p] = np.fft.ifft2(self._central[pw][None] * shift).real / N**2
            return out
        # Fine frequency index k = a S + j is nu = a' + j/S cycles/px (a' = a,
        # or a - N in the upper half): the shift phase exp(-2 pi i nu delta)
        # factors into an alias part and a coarse part; fold over the aliases.
        alias = np.where(np.arange(N) < N // 2, np.arange(N), np.arange(N) - N)
        ax = np.exp(-2j * np.pi * alias[None, :] * delta[:, :1])  # (G, N)
        ay = np.exp(-2j * np.pi * alias[None, :] * delta[:, 1:])
        coarse = np.arange(S) / S
        bx = np.exp(-2j * np.pi * coarse[None, :] * delta[:, :1])  # (G, S)
        by = np.exp(-2j * np.pi * coarse[None, :] * delta[:, 1:])
        for p, pw in enumerate(powers):
            folded = (ax @ self._kfold[pw]).reshape(len(delta), N, S * S)
            folded = np.einsum("ga,gax->gx", ay, folded).reshape(len(delta), S, S)
            folded *= by[:, :, None] * bx[:, None, :]
            out[:, p] = np.fft.ifft2(folded).real / N**2
        return out


def _sums(image, kernel, x0, powers, fill_bad):
    """Kernel sums over stamps around the (G, 2) centres; also a bad-stamp mask."""
    S = kernel.S
    base = np.floor(x0 + 0.5).astype(int)
    delta = x0 - base
    offs = np.fft.fftfreq(S, d=1.0 / S).astype(int)  # wrapped pixel offsets
    ny, nx = image.shape
    xs = base[:, 0, None] + offs[None, :]
    ys = base[:, 1, None] + offs[None, :]
    inside = ((xs.min(1) >= 0) & (xs.max(1) < nx) & (ys.min(1) >= 0) & (ys.max(1) < ny))
    xs = np.clip(xs, 0, nx - 1)
    ys = np.clip(ys, 0, ny - 1)
    stamps = image[ys[:, :, None], xs[:, None, :]]  # (G, S, S) in wrapped order
    finite = np.all(np.isfinite(stamps), axis=(1, 2))
    stamps = np.where(np.isfinite(stamps), stamps, fill_bad)
    flags = np.where(inside, 0, fl.EDGE) | np.where(finite, 0, fl.NONFINITE)
    if kernel.out_of_band < ALIAS_TOLERANCE:
        # Parseval: sum_m o[m] K(m - delta) = S^-2 sum_j O[j] conj(K^[j] e^{-2 pi i nu_j delta}) / N^2,
        # one FFT per stamp instead of one inverse FFT per kernel.
        nu = np.fft.fftfreq(S)
        bx = np.exp(2j * np.pi * nu[None, :] * delta[:, :1])
        by = np.exp(2j * np.pi * nu[None, :] * delta[:, 1:])
        O = np.fft.fft2(stamps) * by[:, :, None] * bx[:, None, :]
        K = np.stack([np.conj(kernel._central[pw]) for pw in powers])
        return np.einsum("gyx,pyx->gp", O, K).real / (S * S * kernel.N**2), flags
    K = kernel.at_pixels(powers, delta)
    return np.einsum("gyx,gpyx->gp", stamps, K), flags


def deconvolved_moments(image, x, y, kernel, *, n_iter=4, chunk=64):
    """Intrinsic (PSF-free) Gaussian-weighted moments through deconvolved kernels.

    Parameters
    ----------
    image : (ny, nx) array
        Image, ``image[y, x]`` (:mod:`ksbcore.conventions`).
    x, y : (G,) array_like
        Starting positions, 0-based pixels, (x, y) order (e.g. the centroids of
        ``measure_moments``).
    kernel : DeconvolvedWeight
        Kernels for the PSF at these galaxies and the target ``omega_t``.
    n_iter : int
        Newton iterations of the intrinsic centroid (eq:centroid with the
        weight ``w_{omega_t}``): ``x0 += (I - J/omega_t^2)^-1 <theta - x0>``.
    chunk : int
        Galaxies per vectorised batch (memory ~ chunk x 1 MB).

    Returns
    -------
    astropy.table.Table
        One row per galaxy, in input order, with the columns of
        ``measure_moments``: ``x, y`` (intrinsic weighted centroid, pixels),
        ``x_input, y_input``, ``omega`` (= ``omega_t``), ``flux`` (``I``),
        ``j11 ... j2222``, ``d2, e1, e2, lam, mu1, mu2, nu1, nu2`` (spinors
        normalised with ``omega_t``) and ``flags`` (``EDGE`` when the
        ``S x S`` stamp leaves the image, ``NONFINITE``, ``NONPOSITIVE_FLUX``,
        ``NOT_POSITIVE_DEFINITE``; NaN there).

    Notes
    -----
    The moments are the intrinsic galaxy's, so they are already corrected for
    the PSF (stages a and i).  If the kernel was built with ``phi`` they are
    also corrected for the camera; otherwise apply
    ``correct(table, stages="d", phi=...)``.  Then ``shear``.  ``x, y`` are
    observed pixel positions either way.
    """
    image = np.asarray(image, dtype=float)
    if image.ndim != 2:
        msg = f"image must be 2-D, got shape {image.shape}"
        raise DataError(msg)
    x = np.atleast_1d(np.asarray(x, dtype=float))
    y = np.atleast_1d(np.asarray(y, dtype=float))
    if x.shape != y.shape or x.ndim != 1:
        msg = f"x and y must be 1-D of the same length, got {x.shape} and {y.shape}"
        raise DataError(msg)
    G = len(x)
    w2 = kernel.omega_t**2
    x0 = np.stack([x, y], -1)
    flags = np.where(np.isfinite(x0).all(1), 0, fl.OFF_IMAGE).astype(np.int64)
    x0 = np.where(np.isfinite(x0), x0, 0.0)
    results = np.full((G, len(_CENTROID) + len(_QUARTIC)), np.nan)
    for start in range(0, G, chunk):
        sl = slice(start, start + chunk)
        c = x0[sl].copy()
        for _ in range(n_iter):
            s, _ = _sums(image, kernel, c, _CENTROID, 0.0)
            with np.errstate(invalid="ignore", divide="ignore"):
                mx, my = s[:, 1] / s[:, 0], s[:, 2] / s[:, 0]
                # Newton step for a Gaussian weight: (I - J/omega^2)^-1 <theta - x0>
                a = 1 - s[:, 3] / s[:, 0] / w2
                b = -s[:, 4] / s[:, 0] / w2
                d = 1 - s[:, 5] / s[:, 0] / w2
                det = a * d - b * b
                step = np.stack([(d * mx - b * my) / det, (a * my - b * mx) / det], -1)
                step = step @ kernel.jacobian.T  # true-frame step -> observed pixels
            ok = np.all(np.isfinite(step), axis=1, keepdims=True) & (np.abs(step) < kernel.S / 4).all(1, keepdims=True)
            c = c + np.where(ok, step, 0.0)
        s, stage_flags = _sums(image, kernel, c, _CENTROID + _QUARTIC, 0.0)
        x0[sl] = c
        results[sl] = s
        flags[sl] |= np.where(flags[sl] & fl.OFF_IMAGE, 0, stage_flags)
    flux = results[:, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        norm = results / flux[:, None]
    J = np.stack([np.stack([norm[:, 3], norm[:, 4]], -1), np.stack([norm[:, 4], norm[:, 5]], -1)], -2)
    comp = dict(zip(_QUARTIC, norm[:, len(_CENTROID):].T))
    J4 = np.empty((G, 2, 2, 2, 2))
    for idx in itertools.product(range(2), repeat=4):
        n_x = 4 - sum(idx)
        J4[(...,) + idx] = comp[n_x, 4 - n_x]
    measured = flags == 0
    flags |= np.where(measured & ~(flux > 0), fl.NONPOSITIVE_FLUX, 0)  # also NaN flux
    flags |= np.where(measured & (flux > 0) & ~is_positive_definite(J), fl.NOT_POSITIVE_DEFINITE, 0)
    bad = flags != 0
    J[bad] = np.nan
    J4[bad] = np.nan
    omega = np.full(G, kernel.omega_t)
    cols = {"x": np.where(bad, np.nan, x0[:, 0]), "y": np.where(bad, np.nan, x0[:, 1]),
            "x_input": x, "y_input": y, "omega": omega, "flux": np.where(bad, np.nan, flux),
            **quad_columns(J, "j"), **quartic_columns(J4, "j"), **shape_columns(J, J4, omega),
            "flags": flags}
    return Table(cols)
