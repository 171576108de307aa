"""Arguments as users pass them, checked once at the public boundary.

The numeric kernels take plain float arrays; these small validators turn what
a user hands the public functions into them, or raise a one-line
:class:`ksbcore.errors.DataError`:

- numpy masked arrays: an image's mask (and a variance map's) is merged with
  ``mask=`` (True = bad pixel) and the masked pixels are filled with 0, so
  uninitialised memory under the mask (``np.ma.masked_all``) is never read;
  masked positions or widths become NaN (flag ``OFF_IMAGE`` / an error);
- :class:`astropy.units.Quantity` (and Table columns with a unit): pixel
  units (``u.pix``) and dimensionless values are converted to pixels; any
  other unit (``2 * u.arcmin``) is refused, since the pixel scale is the
  caller's to apply;
- strings, booleans, objects, nested sequences are refused, never coerced
  (``np.asarray("2.0", float)`` would succeed);
- lengths must match exactly: a scalar applies to every object, but arrays of
  different lengths are an error, never broadcast.
"""

import numpy as np
from astropy import units as u
from astropy.table import Table

from .errors import DataError

__all__ = ["pixels", "numbers", "image_inputs", "matching_lengths", "table"]

_ALLOWED = {"pix": (u.pix, u.dimensionless_unscaled), "pix2": (u.pix**2, u.dimensionless_unscaled)}


def _unit_of(value):
    unit = getattr(value, "unit", None)
    return None if unit is None else u.Unit(unit)


def _strip_unit(value, name, what):
    """The plain values of a Quantity or unit-carrying column in pixels."""
    unit = _unit_of(value)
    if unit is None:
        return value
    if unit in _ALLOWED[what]:
        return np.ma.asarray(getattr(value, "value", value))
    if what == "pix2":
        raise DataError(f"{name}: has unit {unit}; give pixel^2 (convert with your pixel scale first)")
    kind = "an angle" if unit.physical_type == "angle" else f"in {unit}"
    raise DataError(f"{name}: is {kind}; give pixels (e.g. (value / pixel_scale).to_value(u.pix) "
                    f"with your instrument's pixel scale, 0.0996 arcsec/px for WFPC2 WF)")


def numbers(value, name, *, unit="pix", allow_scalar=True, ndim=1):
    """Plain float64 values of a number or a 1-D sequence of numbers.

    Parameters
    ----------
    value : number, array_like, Quantity, masked array
    name : str
        For messages.
    unit : {"pix", "pix2", None}
        What a Quantity must be convertible to (None: no unit allowed).
    allow_scalar : bool
        Accept a 0-D value.
    ndim : int
        Most dimensions allowed.

    Returns
    -------
    ndarray of float64 (masked entries NaN)
    """
    if isinstance(value, (str, bytes)):
        raise DataError(f"{name}: must be numbers, got the string {value!r}")
    if unit is None and _unit_of(value) not in (None, u.dimensionless_unscaled):
        raise DataError(f"{name}: must be plain numbers, got a value with unit {_unit_of(value)}")
    plain = _strip_unit(value, name, unit) if unit else getattr(value, "value", value)
    try:
        raw = np.ma.asarray(plain)
    except (TypeError, ValueError):
        raise DataError(f"{name}: must be numbers, got {type(value).__name__}") from None
    if raw.dtype.kind not in "iuf":
        what = "booleans" if raw.dtype.kind == "b" else f"dtype {raw.dtype}"
        raise DataError(f"{name}: must be numbers, got {what}")
    if raw.ndim > ndim or (raw.ndim == 0 and not allow_scalar):
        raise DataError(f"{name}: must be {'a number or ' if allow_scalar else ''}a 1-D sequence, "
                        f"got shape {raw.shape}")
    return np.ma.filled(raw.astype(np.float64), np.nan)


def pixels(value, name, **kwargs):
    """:func:`numbers` in pixels (a Quantity in ``u.pix`` converted, angles refused)."""
    return numbers(value, name, unit="pix", **kwargs)


def matching_lengths(**arrays):
    """The common length of 1-D arrays (0-D ones apply to all); DataError if they differ."""
    sizes = {k: np.size(v) for k, v in arrays.items() if np.ndim(v) == 1}
    if len(set(sizes.values())) > 1:
        listed = ", ".join(f"{k} has {n}" for k, n in sizes.items())
        raise DataError(f"{', '.join(sizes)}: must have the same length ({listed}); nothing is broadcast")
    return next(iter(sizes.values()), 1)


def image_inputs(image, mask=None, variance=None, name="image"):
    """An image, its mask and variance as plain arrays, masked arrays' masks merged.

    Returns
    -------
    image : ndarray
        Masked pixels filled with 0 (never read: they are masked).
    mask : ndarray of bool or None
        ``mask`` OR the image's mask OR the variance map's mask.
    variance : float, ndarray or None
        Masked entries filled with 0.
    """
    if isinstance(image, (str, bytes)):
        raise DataError(f"{name}: must be a 2-D array, got the string {image!r}")
    if _unit_of(image) is not None:
        image = np.asarray(getattr(image, "value", image))  # pixel values: their unit does not matter here
    masks = []
    if isinstance(image, np.ma.MaskedArray):
        masks.append(np.ma.getmaskarray(image))
        image = image.filled(0) if image.dtype.kind in "iuf" else image.data
    if isinstance(mask, np.ma.MaskedArray):
        mask = mask.filled(True)  # a masked mask entry: unknown, so bad
    if isinstance(variance, np.ma.MaskedArray):
        if np.ndim(variance) == 2:
            masks.append(np.ma.getmaskarray(variance))
        variance = variance.filled(0) if variance.dtype.kind in "iuf" else variance.data
    if variance is not None and _unit_of(variance) is not None:
        variance = np.asarray(getattr(variance, "value", variance))
    if isinstance(variance, (str, bytes, bool, np.bool_)):
        raise DataError(f"variance: must be a number or a map, got {variance!r}")
    if masks:
        shape = np.shape(image)
        for extra in masks:
            if extra.shape != shape:
                raise DataError(f"mask: a masked array's mask has shape {extra.shape}, the image {shape}")
        merged = np.logical_or.reduce(masks)
        if mask is not None:
            given = np.asarray(mask)
            if given.shape != shape:
                raise DataError(f"mask: must have the image's shape {shape}, got {given.shape}")
            if given.dtype.kind not in "biu":
                raise DataError(f"mask: must be boolean (True = bad pixel), got dtype {given.dtype}")
            merged = merged | (given != 0)
        mask = merged
    return image, mask, variance


def table(value, name, *, optional=False):
    """An astropy Table from a Table or a mapping of equal-length columns.

    ``None`` is allowed only with ``optional``; anything else (a list, an
    array, a number) is a one-line DataError.
    """
    if value is None and optional:
        return None
    if isinstance(value, Table):
        return value
    if isinstance(value, dict):
        lengths = {k: len(np.atleast_1d(v)) for k, v in value.items()}
        if len(set(lengths.values())) > 1:
            raise DataError(f"{name}: columns of different lengths ({lengths}); nothing is broadcast")
        try:
            return Table({k: np.atleast_1d(v) for k, v in value.items()})
        except (TypeError, ValueError) as exc:
            raise DataError(f"{name}: cannot be read as a table ({exc})") from None
    raise DataError(f"{name}: must be an astropy Table (e.g. from measure_moments) or a dict of columns, "
                    f"got {type(value).__name__}")
