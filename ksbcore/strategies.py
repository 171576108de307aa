"""Correction methods as strategies: what ``params.method`` selects.

A strategy says how galaxies are measured (:meth:`CorrectionStrategy.measure`,
by default the field measurement of :mod:`ksbcore.measure`; a method that
measures through the PSF model, such as a deconvolution, sets
``measures_through_psf``), how the stars' measured moments become the PSF the
galaxies are corrected with, which PSF-field model it fits (``psf_field``) and
how measured galaxy moments are corrected, stage by stage
(:class:`ksbcore.vocabulary.Stage`).  The per-pointing work
(:mod:`ksbcore.pointing`) and the star chain (:mod:`ksbcore.pipeline`) only
call :func:`get`; they never test the method's name.

``improved`` and ``paper`` are :class:`MomentStrategy` instances: the
moment-based engine with its ``method`` switch (:func:`ksbcore.psf.psf_moments`,
:func:`ksbcore.correct.correct_stages`).  ``exact`` is
:class:`ksbcore.exact_method.ExactStrategy`: galaxies deconvolved by the
pixel-level PSF model (PSF field ``"pixel"``).

Adding a method: a :class:`ksbcore.vocabulary.Method` member, a subclass of
:class:`CorrectionStrategy`, and ``register(YourStrategy(...))``.
"""

from . import correct as _correct
from .errors import DataError
from .measure import measure_field
from .psf import psf_moments
from .vocabulary import MOMENT_METHODS, Method, Stage

__all__ = ["CorrectionStrategy", "MomentStrategy", "register", "get", "names"]

_REGISTRY = {}


class CorrectionStrategy:
    """Interface of a correction method.

    Attributes
    ----------
    name : str
        The :class:`~ksbcore.vocabulary.Method` value it is registered under.
    psf_field : str
        The PSF-field model it needs (a :func:`ksbcore.psfmodel.register` kind).
    measures_through_psf : bool
        True if :meth:`measure` uses the PSF model (the galaxies' measurement
        is then cached with the PSF model's parameters, and re-done when they change).
    """

    name = None
    psf_field = "polynomial"
    measures_through_psf = False

    def measure(self, images, catalogue, omega, name, *, psf_model=None):
        """Measured moments of a field's objects (a :func:`ksbcore.measure_moments`
        table with ``chip, sky, noise``); by default :func:`ksbcore.measure.measure_field`
        (``psf_model`` unused)."""
        return measure_field(images, catalogue, omega, name)

    def star_psf(self, stars, omega_star):
        """PSF moments at the stars from their measured moments (before the
        camera correction): a :func:`ksbcore.psf_moments` table."""
        raise NotImplementedError

    def correct(self, moments, psf, phi, stages):
        """Corrected moments after each stage.

        Parameters
        ----------
        moments : Table
            Measured moments (:func:`ksbcore.measure_moments` columns).
        psf : Table
            The PSF model at each object (a ``psf_moments``-like table).
        phi : (N, 2, 2) array or None
            Camera distortion at each object (None: no camera distortion).
        stages : str
            Letters of the last stage to reach (:attr:`Stage.letters`):
            ``"dai"`` for galaxies, ``"da"`` for stars corrected as galaxies.

        Returns
        -------
        dict of Stage -> Table
            The stages applied, in order, without :attr:`Stage.RAW`.
        """
        raise NotImplementedError


class MomentStrategy(CorrectionStrategy):
    """The moment-based chains ``improved`` and ``paper`` (:mod:`ksbcore.correct`)."""

    def __init__(self, method):
        self.name = Method(method).value

    def star_psf(self, stars, omega_star):
        return psf_moments(stars, omega_star, method=self.name)

    def correct(self, moments, psf, phi, stages):
        Stage.parse(stages)  # the stages of the pipeline only (not e.g. "ai")
        tables = _correct.correct_stages(moments, psf, phi=phi, stages=stages, method=self.name)
        return {Stage.parse(key): table for key, table in tables.items() if key != Stage.RAW.key}


def register(strategy):
    """Make ``strategy`` available as ``params.method == strategy.name``."""
    _REGISTRY[Method(strategy.name).value] = strategy
    return strategy


def names():
    """The registered method names, in registration order."""
    return tuple(_REGISTRY)


def get(name):
    """The strategy registered as ``name`` (a :class:`DataError` naming the choices if none)."""
    try:
        return _REGISTRY[str(name)]
    except KeyError:
        msg = f"method={name!r} (expected one of {', '.join(_REGISTRY)})"
        raise DataError(msg) from None


for _method in MOMENT_METHODS:
    register(MomentStrategy(_method))

# registers "exact" (imported last: it builds on this module's interface)
from . import exact_method  # noqa: E402,F401
