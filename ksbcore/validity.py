"""The validity simulation of section "validity" (fig:errors) for one PSF of a data set.

:func:`ksbcore.diagnostics.validity_errors` simulates noiseless elliptical
Gaussian galaxies in a given PSF; this module chooses that PSF as the paper
does and keeps the result: the instrument's optical PSF at its reference
position (:meth:`ksbcore.instrument.Instrument.reference_position`; WFPC2:
WF2 pixel (100, 100), as the paper's Tiny Tim PSF), drawn 10x oversampled,
or a Gaussian with the fitted PSF model's moments there (the method is exact
for it, so only numerical errors remain).
"""

import importlib.util

import numpy as np

from . import diagnostics, wfpc2
from .cache import LRUCache
from .errors import DataError

__all__ = ["SIZES", "ELLIPTICITIES", "SCALE", "optics_available", "validity_psf", "validity_table"]

#: Galaxy sizes d of the simulation, pixels (the paper: 1 < d < 4).
SIZES = (1.0, 1.5, 2.0, 2.5, 3.0, 4.0)
#: Ellipticity moduli of the simulated galaxies.
ELLIPTICITIES = tuple(np.round(np.linspace(0.0, 0.8, 9), 3))
#: Instrument pixels per fine pixel: 10x oversampled, as the paper.
SCALE = 0.1
#: Focus of the optical PSF, microns of secondary-mirror despace (the Survey Strip's).
FOCUS_UM = -1.5
#: Instruments with an optical PSF model (:mod:`ksbcore.simulate.optics`, needs GalSim).
_OPTICS = {wfpc2.WFPC2.name}
_TABLES = LRUCache(32)


def optics_available(instrument=wfpc2.WFPC2):
    """Whether the optical PSF of ``instrument`` can be drawn (GalSim, the ``sim``
    extra, installed, and an optics model of that instrument)."""
    return instrument.name in _OPTICS and importlib.util.find_spec("galsim") is not None


def validity_psf(kind, fitted_psf=None, *, instrument=wfpc2.WFPC2, focus_um=FOCUS_UM):
    """The PSF of the validity simulation.

    Parameters
    ----------
    kind : {"optics", "gaussian"}
        "optics": the instrument's optical PSF
        (:func:`ksbcore.simulate.optics.wfpc2_psf`, Tiny Tim's numbers) at
        its reference position, drawn :data:`SCALE` oversampled without pixel
        response; needs :func:`optics_available`.  "gaussian": the unweighted
        moments of the fitted PSF-field model there (``fitted_psf`` required).
    fitted_psf : ksbcore.psfmodel.PSFField, optional
    instrument : ksbcore.instrument.Instrument
    focus_um : float
        Focus of the optical PSF, microns.

    Returns
    -------
    ndarray or tuple
        The oversampled image (``[y, x]``), or ``(p11, p12, p22)`` (pixels^2).

    Raises
    ------
    ksbcore.errors.DataError
        No optical model for the instrument, or no fitted PSF for "gaussian".
    """
    chip, x, y = instrument.reference_position()
    if kind == "optics":
        if not optics_available(instrument):
            raise DataError(f"no optical PSF model of {instrument.name} here (needs GalSim and a model of the "
                            "instrument): use the Gaussian PSF")
        from .simulate import optics  # deferred: GalSim is an optional dependency (the sim extra)

        size = int(round(16 / SCALE)) + 1
        profile = optics.wfpc2_psf(chip, x, y, focus_um=focus_um)
        return profile.drawImage(nx=size, ny=size, scale=SCALE, method="no_pixel").array
    if kind != "gaussian":
        raise DataError(f"validity PSF kind={kind!r} (expected 'optics' or 'gaussian')")
    if fitted_psf is None:
        raise DataError("the Gaussian validity PSF needs the fitted PSF model")
    there = fitted_psf.evaluate(chip, x, y)
    return tuple(float(there[c][0]) for c in ("p11", "p12", "p22"))


def validity_table(kind, *, omega_star, omega_min, method, fitted_psf=None, instrument=wfpc2.WFPC2):
    """fig:errors for one PSF (:func:`ksbcore.diagnostics.validity_errors` on
    :data:`SIZES` x :data:`ELLIPTICITIES`), cached per process on the PSF
    (its moments, or the optics position), ``omega_star``, ``omega_min`` and
    ``method`` (a moment chain, :func:`ksbcore.vocabulary.moment_chain`)."""
    psf = validity_psf(kind, fitted_psf, instrument=instrument)
    where = (instrument.name, instrument.reference_position())
    key = (kind, psf if kind == "gaussian" else where, float(omega_star), float(omega_min), method)
    return _TABLES.get(key, lambda: diagnostics.validity_errors(
        psf, sizes=SIZES, ellipticities=ELLIPTICITIES, scale=SCALE, omega_star=omega_star, omega_min=omega_min,
        method=method))
