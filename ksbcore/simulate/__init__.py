"""GalSim simulation of WFPC2 images (optional extra ``sim``: galsim, sep).

Nothing else in ksbcore imports this package.  See :mod:`.optics` for the PSF
model and :mod:`.fields` for the simulated data set (:func:`make_sample_data`).
"""

from .optics import draw_psf_stamp, wfpc2_psf  # noqa: F401

__all__ = ["wfpc2_psf", "draw_psf_stamp"]
