"""Accuracy of the simulator's interpolated PSF grid against GalSim's OpticalPSF.

For random positions on a chip, compares the weighted moments (omega = 2 px,
on the finely sampled pixel-free PSF, camera distortion included) of
:class:`ksbcore.simulate.render.PSFGrid` with those of the directly built
``OpticalPSF`` (re-centred the same way), and prints the largest and rms
differences in e1, e2 and the relative difference in d^2.

Usage::

    python validation/simulate_psf_accuracy.py [--chip 4] [--n 30] [--nodes 10]
"""

import argparse
import time

import numpy as np

from ksbcore.simulate import render
from study_results import write
from ksbcore.simulate.fields import STAR_FIELDS
from ksbcore.simulate.optics import apply_jacobian


def moments(img, omega, fine):
    n = img.shape[0]
    u = (np.arange(n) - (n - 1) / 2) / fine
    w = img * np.exp(-(u[None, :] ** 2 + u[:, None] ** 2) / (2 * omega ** 2))
    j11, j22 = (w * u[None, :] ** 2).sum(), (w * u[:, None] ** 2).sum()
    j12 = (w * u[None, :] * u[:, None]).sum()
    return np.array([(j11 - j22) / (j11 + j22), 2 * j12 / (j11 + j22), (j11 + j22) / (2 * w.sum())])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--chip", type=int, default=4)
    parser.add_argument("--n", type=int, default=30)
    parser.add_argument("--nodes", type=int, default=10)
    args = parser.parse_args()
    state = STAR_FIELDS["NGC6572"][0]
    t0 = time.time()
    grid = render.PSFGrid(args.chip, state, nodes=args.nodes)
    print(f"grid of {args.nodes}x{args.nodes} nodes: {time.time() - t0:.0f} s")
    rng = np.random.default_rng(1)
    fine, n = grid.fine, grid.images.shape[-1]
    diffs = []
    for x, y in rng.uniform(0, 799, (args.n, 2)):
        _, _, jac = render.distortion_at(args.chip, x, y, True, observed=True)
        psf = apply_jacobian(state.psf(args.chip, x, y), jac[0])
        first = psf.drawImage(nx=n, ny=n, scale=1 / fine, method="no_pixel").array
        cx, cy = render._weighted_centroid(first, fine)
        direct = psf.drawImage(nx=n, ny=n, scale=1 / fine, method="no_pixel", offset=(-cx * fine, -cy * fine)).array
        a, b = moments(direct, 2.0, fine), moments(grid.image(x, y), 2.0, fine)
        diffs.append((b[0] - a[0], b[1] - a[1], b[2] / a[2] - 1))
    d = np.abs(np.array(diffs))
    print(f"chip {args.chip}, {args.n} positions: max |de1| {d[:, 0].max():.1e}, max |de2| {d[:, 1].max():.1e}, "
          f"max |dd2/d2| {d[:, 2].max():.1e}; rms {np.sqrt((d ** 2).mean(0))}")
    diffs = np.array(diffs)
    write("simulate_psf_accuracy", {"de1": diffs[:, 0], "de2": diffs[:, 1], "dd2_over_d2": diffs[:, 2]},
          chip=args.chip, nodes=args.nodes, description="PSFGrid minus OpticalPSF weighted moments (omega = 2 px)")


if __name__ == "__main__":
    main()
