"""Star stamps and the weighted centroid of :mod:`ksbcore.epsf` (the effective-PSF fit's inputs and its gauge).

Conventions: :mod:`ksbcore.conventions` (0-based pixels, ``(x, y)`` order,
``image[y, x]``).  Flags: :mod:`ksbcore.flags`.
"""

import numpy as np

from . import flags as fl

#: Gaussian weight width (pixels) of the centroid that defines the PSF's centre.
CENTROID_OMEGA = 2.0


def _cut(image, mask, variance, x, y, S):
    """S x S stamps (wrapped offset order) about the nearest pixels; flags; noise per stamp."""
    ny, nx = image.shape
    K = x.size
    flags = np.zeros(K, dtype=np.int64)
    finite_pos = np.isfinite(x) & np.isfinite(y)
    with np.errstate(invalid="ignore"):
        on = finite_pos & (x >= -0.5) & (x < nx - 0.5) & (y >= -0.5) & (y < ny - 0.5)
    flags[~on] |= fl.OFF_IMAGE
    bx = np.floor(np.where(on, x, 0.0) + 0.5).astype(int)
    by = np.floor(np.where(on, y, 0.0) + 0.5).astype(int)
    offs = np.fft.fftfreq(S, d=1.0 / S).astype(int)
    xs, ys = bx[:, None] + offs, by[:, None] + offs
    inside = (xs.min(1) >= 0) & (xs.max(1) < nx) & (ys.min(1) >= 0) & (ys.max(1) < ny)
    flags[on & ~inside] |= fl.EDGE
    yi, xi = np.clip(ys, 0, ny - 1)[:, :, None], np.clip(xs, 0, nx - 1)[:, None, :]
    stamps = image[yi, xi].astype(float)
    bad = ~np.isfinite(stamps)
    if mask is not None:
        masked = mask[yi, xi]
        flags[on & inside & masked.any((1, 2))] |= fl.MASKED
        bad |= masked
    flags[on & inside & ~np.isfinite(stamps).all((1, 2))] |= fl.NONFINITE
    if variance is None:
        noise = np.ones(K)
    elif np.ndim(variance) == 0:
        noise = np.full(K, float(variance))
    else:
        v = variance[yi, xi]
        with np.errstate(invalid="ignore"):
            noise = np.nanmean(np.where(bad, np.nan, v), (1, 2))
        flags[on & inside & ~np.isfinite(v).all((1, 2))] |= fl.NONFINITE
    stamps[bad] = 0.0
    delta = np.stack([np.where(on, x, 0.0) - bx, np.where(on, y, 0.0) - by], -1)
    return stamps, flags, noise, np.stack([bx, by], -1), delta


def _weighted_centroid(images, N, omega=CENTROID_OMEGA, n_iter=4):
    """Gaussian-weighted centroid (eq:centroid) of fine images (K, M, M), centre index M//2; pixels."""
    M = images.shape[-1]
    u = (np.arange(M) - M // 2) / N
    c = np.zeros((len(images), 2))
    for _ in range(n_iter):
        dx = u[None, :] - c[:, :1]  # (K, M) along x
        dy = u[None, :] - c[:, 1:]
        wx, wy = np.exp(-dx**2 / (2 * omega**2)), np.exp(-dy**2 / (2 * omega**2))
        # separable weight: sums of dy^q dx^p w I as two contractions
        Ax = np.stack([wx, wx * dx, wx * dx**2], 1)  # (K, 3, M)
        Ay = np.stack([wy, wy * dy, wy * dy**2], 1)
        s = np.matmul(np.matmul(Ay, images), np.swapaxes(Ax, 1, 2))  # (K, q, p)
        f = s[:, 0, 0]
        mx, my = s[:, 0, 1] / f, s[:, 1, 0] / f
        cxx = s[:, 0, 2] / f - mx**2
        cxy = s[:, 1, 1] / f - mx * my
        cyy = s[:, 2, 0] / f - my**2
        a, b, d = 1 - cxx / omega**2, -cxy / omega**2, 1 - cyy / omega**2
        det = a * d - b * b
        c = c + np.stack([(d * mx - b * my) / det, (a * my - b * mx) / det], -1)
    return c
