"""The instrument interface: what the chain needs to know about a camera.

An :class:`Instrument` gives the chips (all, and the science chips used by
default), each chip's shape and centre (0-based pixels in (x, y) order, see
:mod:`ksbcore.conventions`), the pixel scale, the camera-distortion
solutions (``distortion_matrix``, eq:phi_def) and a mosaic layout for plots.
A data set names its instrument in its manifest (``instrument = "WFPC2"``,
the default); :func:`get` finds it.

:class:`ksbcore.wfpc2.WFPC2` is the first implementation.  :class:`Camera`
describes a camera of identical rectangular chips without (or with a
constant) camera distortion in a few numbers, e.g. for tests.  Adding an
instrument: a subclass (or a :class:`Camera`) in its own module, and
``register(instance)``; the package imports :mod:`ksbcore.wfpc2`, which
registers WFPC2.
"""

import abc

import numpy as np

from .errors import DataError

__all__ = ["Instrument", "Camera", "register", "unregister", "get", "names", "all_distortion_solutions",
           "DISTORTION_NONE"]

#: The distortion "solution" of data without camera distortion.
DISTORTION_NONE = "none"
_REGISTRY = {}


class Instrument(abc.ABC):
    """A camera.

    Attributes
    ----------
    name : str
        As the manifest's ``instrument`` key gives it.
    chips : tuple of int
        Every chip.
    science_chips : tuple of int
        The chips used by default for the PSF model, the statistics and the shear.
    distortion_solutions : tuple of str
        Camera-distortion solutions :meth:`distortion_matrix` knows (empty: none).
    default_distortion : str
        The solution used by default (:data:`DISTORTION_NONE` if there is none).
    """

    name = None
    chips = ()
    science_chips = ()
    distortion_solutions = ()
    default_distortion = DISTORTION_NONE

    @abc.abstractmethod
    def chip_shape(self, chip):
        """``(nx, ny)``: columns and rows of the chip, pixels (pixel order, not numpy's)."""

    @abc.abstractmethod
    def pixel_scale_arcsec(self, chip):
        """Arcsec per pixel of the chip."""

    @abc.abstractmethod
    def distortion_matrix(self, chip, x, y, solution):
        """phi_ij (eq:phi_def), ``(N, 2, 2)``, of the camera distortion at chip
        pixels ``(x, y)`` (chips one per position or a scalar)."""

    @abc.abstractmethod
    def chip_to_mosaic(self, chip, x, y):
        """Chip pixels to the plane of a plot of every chip, ``(X, Y)``."""

    @abc.abstractmethod
    def mosaic_angle_deg(self, chip):
        """Angle of the chip's +x axis in the mosaic, degrees counter-clockwise."""

    def chip_name(self, chip):
        """Label of the chip in plots and messages."""
        return str(chip)

    def chip_center(self, chip):
        """Centre of the chip, ``((nx - 1) / 2, (ny - 1) / 2)`` pixels: the
        centre of the rotated ellipticities (:mod:`ksbcore.conventions`)."""
        nx, ny = self.chip_shape(int(chip))
        return (nx - 1) / 2.0, (ny - 1) / 2.0

    def centers(self, chip):
        """Centres ``(xc, yc)`` of the chips of an array of objects (arrays of its shape)."""
        chip = np.asarray(chip)
        xc, yc = np.zeros(chip.shape), np.zeros(chip.shape)
        for c in np.unique(chip):
            sel = chip == c
            xc[sel], yc[sel] = self.chip_center(c) if int(c) in self.chips else (np.nan, np.nan)
        return xc, yc

    def corner_radius(self, chips=None):
        """Largest distance from a chip centre to its corner (the ``chip_shape / 2`` corner), pixels."""
        return float(max(np.hypot(*(n / 2.0 for n in self.chip_shape(c)))
                         for c in (chips if chips is not None else self.chips)))

    def chip_grid(self, chip, step=50):
        """A grid of pixel positions covering the chip, ``step`` pixels apart and
        symmetric about its centre (for whisker plots and chip averages):
        flat arrays ``x, y``, x varying fastest."""
        if step <= 0:
            msg = f"step={step!r}: grid step must be a positive number of pixels"
            raise DataError(msg)
        axes = []
        for size in self.chip_shape(chip):
            n = int(size // step)
            axes.append((size - 1) / 2 - (n - 1) * step / 2 + step * np.arange(n))
        yy, xx = np.meshgrid(axes[1], axes[0], indexing="ij")
        return xx.ravel(), yy.ravel()

    #: Unit of the mosaic plane of :meth:`chip_to_mosaic`, for axis labels.
    mosaic_unit = "px"
    #: One sentence on where the chips sit in the mosaic plot ("" to say nothing).
    mosaic_note = ""

    def reference_position(self):
        """``(chip, x, y)``: where the single-object views (the validity
        simulation, the what-if galaxy) take the PSF and the camera
        distortion; by default the centre of the first science chip."""
        chip = self.science_chips[0]
        return (int(chip), *self.chip_center(chip))

    def chip_outline(self, chip):
        """The chip's edge in the mosaic plane: ``(X, Y)`` of its 4 corners and
        the first again (pixel edges, half a pixel outside the pixel centres)."""
        nx, ny = self.chip_shape(int(chip))
        x = np.array([0, nx, nx, 0, 0], float) - 0.5
        y = np.array([0, 0, ny, ny, 0], float) - 0.5
        return self.chip_to_mosaic(np.full(5, int(chip)), x, y)

    def mosaic_bounds(self, chips=None, margin=0.05):
        """A square ``(lo, hi)`` range for both axes of a mosaic plot of ``chips``
        (default every chip): it holds every chip's outline, with ``margin``
        (a fraction of its side) to spare, centred on them."""
        corners = [self.chip_outline(c) for c in (chips if chips is not None else self.chips)]
        X = np.concatenate([c[0] for c in corners])
        Y = np.concatenate([c[1] for c in corners])
        half = 0.5 * max(np.ptp(X), np.ptp(Y)) * (1 + 2 * margin)
        cx, cy = 0.5 * (X.min() + X.max()), 0.5 * (Y.min() + Y.max())
        return (float(cx - half), float(cx + half)), (float(cy - half), float(cy + half))

    def check_chips(self, chips):
        """``DataError`` naming the chips of ``chips`` the instrument does not have."""
        unknown = [c for c in chips if c not in self.chips]
        if unknown:
            msg = f"{self.name} has no chip(s) {unknown} (its chips: {list(self.chips)})"
            raise DataError(msg)

    def check_distortion(self, solution):
        """``DataError`` if ``solution`` is neither one of the instrument's nor "none"."""
        if solution != DISTORTION_NONE and solution not in self.distortion_solutions:
            known = ", ".join((*self.distortion_solutions, DISTORTION_NONE))
            msg = f"{self.name} has no camera-distortion solution {solution!r} (expected one of {known})"
            raise DataError(msg)


class Camera(Instrument):
    """A camera of identical chips side by side, with no camera distortion.

    Parameters
    ----------
    name : str
    shape : (int, int)
        ``(nx, ny)`` pixels of every chip, in pixel order.
    pixel_scale_arcsec : float
    chips : sequence of int
        Chip numbers (default one chip, 1); all are science chips.
    gap : float
        Pixels between chips in the mosaic (chips laid out along x).
    """

    def __init__(self, name, shape, pixel_scale_arcsec, chips=(1,), gap=20.0):
        self.name = str(name)
        self._shape = (int(shape[0]), int(shape[1]))
        self._scale = float(pixel_scale_arcsec)
        self.chips = self.science_chips = tuple(int(c) for c in chips)
        self._gap = float(gap)

    def chip_shape(self, chip):
        return self._shape

    def pixel_scale_arcsec(self, chip):
        return self._scale

    def distortion_matrix(self, chip, x, y, solution):
        self.check_distortion(solution)
        return np.zeros(np.shape(np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))[0]) + (2, 2))

    def chip_to_mosaic(self, chip, x, y):
        index = np.searchsorted(np.asarray(self.chips), np.asarray(chip))
        return np.asarray(x, float) + index * (self._shape[0] + self._gap), np.asarray(y, float)

    def mosaic_angle_deg(self, chip):
        return 0.0


def register(instrument):
    """Make ``instrument`` available to data sets naming ``instrument.name``."""
    if not isinstance(instrument, Instrument):
        msg = f"{instrument!r} is not an Instrument"
        raise TypeError(msg)
    _REGISTRY[instrument.name] = instrument
    return instrument


def unregister(name):
    """Forget the instrument registered as ``name`` (e.g. a test's camera)."""
    _REGISTRY.pop(name, None)


def names():
    """Names of the registered instruments (the manifest's allowed values)."""
    return tuple(_REGISTRY)


def get(name):
    """The instrument registered as ``name``."""
    try:
        return _REGISTRY[name]
    except KeyError:
        msg = f"instrument {name!r} is not known (known: {', '.join(_REGISTRY)})"
        raise DataError(msg) from None


def all_distortion_solutions():
    """Every registered instrument's distortion solutions, then "none"."""
    seen = [s for inst in _REGISTRY.values() for s in inst.distortion_solutions]
    return (*dict.fromkeys(seen), DISTORTION_NONE)
