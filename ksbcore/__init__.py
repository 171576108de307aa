"""ksbcore: RRG (Rhodes, Refregier & Groth 2000) weak-lensing shape measurement.

The public contract (see the README and ``shared/DESIGN.md``):

- :func:`measure_moments` -- centroids and Gaussian-weighted moments to 4th order
- :func:`psf_moments` -- unweighted PSF moments from star moments
- :func:`correct` -- camera distortion, anisotropic and isotropic PSF corrections
- :func:`shear` -- shear susceptibility G and the shear of an ensemble
- :func:`rotate_ellipticity` -- rotated ellipticities about a chip centre
- :func:`build_psf_image` -- oversampled effective PSF from stars at random sub-pixel positions
- :func:`measure_deconvolved` -- intrinsic (PSF-free) weighted moments through that PSF
- :mod:`ksbcore.wfpc2` -- the WFPC2 instrument, ``distortion_matrix``
- :func:`sample_data_path` -- the shipped (simulated) sample data, from any directory

Conventions (pixels, e, gamma, rotations) are stated once in
:mod:`ksbcore.conventions`.
"""

# first: modules imported below record it in their outputs (ksbcore.outputs.table_meta)
__version__ = "0.1.0"

# ``ksbcore.correct`` and ``ksbcore.shear`` are the modules, callable as the
# functions of the public contract (ksbcore._callable): no function shadows a module.
from . import correct, shear
from .moments import measure_moments
from .psf import psf_moments
from .shapes import rotate_ellipticity
# the built-in PSF-field model and instrument register themselves (ksbcore.psfmodel, ksbcore.instrument)
from . import psffield, wfpc2  # noqa: F401
from .io import sample_data_path
from .pixelfield import build_psf_image
from .exact import measure_deconvolved


__all__ = ["measure_moments", "psf_moments", "correct", "shear", "rotate_ellipticity", "build_psf_image",
           "measure_deconvolved", "sample_data_path",
           "__version__"]
