"""ksbcore: RRG (Rhodes, Refregier & Groth 2000) weak-lensing shape measurement.

The public contract (see the README and ``shared/DESIGN.md``):

- :func:`measure_moments` -- centroids and Gaussian-weighted moments to 4th order
- :func:`psf_moments` -- unweighted PSF moments from star moments
- :func:`correct` -- camera distortion, anisotropic and isotropic PSF corrections
- :func:`shear` -- shear susceptibility G and the shear of an ensemble
- :func:`rotate_ellipticity` -- rotated ellipticities about a chip centre
- :mod:`ksbcore.wfpc2` -- the WFPC2 instrument, ``distortion_matrix``

Conventions (pixels, e, gamma, rotations) are stated once in
:mod:`ksbcore.conventions`.
"""

import importlib

__version__ = "0.1.0"

# Public name -> module that defines it; imported on first use so that
# ``import ksbcore`` stays cheap for the CLI and the dashboard.
_EXPORTS = {
    "measure_moments": "moments",
    "psf_moments": "psf",
    "correct": "correct",
    "shear": "shear",
    "rotate_ellipticity": "shapes",
}

__all__ = [*_EXPORTS, "__version__"]


def __getattr__(name):
    if name in _EXPORTS:
        module = importlib.import_module(f".{_EXPORTS[name]}", __name__)
        return getattr(module, name)
    raise AttributeError(f"module 'ksbcore' has no attribute {name!r}")
