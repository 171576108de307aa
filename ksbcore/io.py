"""Reading and writing images, catalogues and data sets, with clear errors.

Every failure here raises :class:`ksbcore.errors.DataError` with one line that
names the file and the problem; nothing is dropped or repaired silently.
Positions are 0-based pixels in (x, y) order (see :mod:`ksbcore.conventions`);
1-based catalogues (SExtractor, IRAF, FOCAS) are converted only when the
caller says so with ``one_based=True``.

Images
    FITS, either one HDU per chip (multi-extension, as archival WFPC2 files:
    one ``SCI`` extension per chip with the chip number in ``DETECTOR``) or one
    file per chip (chip number in ``DETECTOR`` or ``CHIP``, or given).

Catalogues
    FITS or ECSV tables read through :mod:`astropy.table`; at least ``x, y``,
    optional ``chip``, ``area`` (detection area, pixels^2), ``kind``, ``mag``.

Data sets
    A directory with a manifest ``dataset.toml``::

        name = "my WFPC2 field"
        simulated = false
        description = "..."
        truth = "truth/shear_truth.ecsv"   # optional: pointing, chip, gamma1_true, gamma2_true

        [[fields]]
        name = "M4"
        kind = "stars"                     # "stars", "model_psf" or "galaxies"
        image = "stars/m4.fits"            # relative to the directory
        catalogue = "stars/m4.ecsv"
        focus_um = -1.5                    # every key: ksbcore.manifest (README "Data sets")

        [[fields]]
        name = "p01"
        kind = "galaxies"
        pointing = "01"
        image = "strip/p01.fits"
        catalogue = "strip/p01.ecsv"
"""

import dataclasses
import json
import os
import tomllib
import warnings
from pathlib import Path

import numpy as np
from astropy.io import fits
from astropy.table import Table
from astropy.utils.exceptions import AstropyUserWarning

from . import outputs
from .errors import DataError
from .fitstiles import decompress_rows
from .manifest import FIELD_KINDS, parse_manifest

MANIFEST_NAME = "dataset.toml"
# Header keywords that carry the chip number, in order of preference.
CHIP_KEYWORDS = ("DETECTOR", "CHIP", "CCDCHIP")
# Lossy tile compression quantisation: noise sigma / q.  q = 64 keeps the
# quantisation noise at ~0.5% of the pixel noise (see the simulator's tests).
COMPRESSION_QUANTIZE_LEVEL = 64


@dataclasses.dataclass(frozen=True)
class ChipImage:
    """One chip's pixels: ``data[y, x]`` (float64, or the file's float32 when
    read with ``dtype=None``), its header and origin.

    ``data`` is read, never written, by ksbcore; ``derived`` keeps what is
    computed from it once per image (the sky and noise of
    :func:`ksbcore.measure.sky_and_noise`), so a re-measurement with other
    weights does not recompute them.
    """

    chip: int
    data: np.ndarray
    header: fits.Header
    path: str
    derived: dict = dataclasses.field(default_factory=dict, repr=False, compare=False)

    @property
    def shape(self):
        return self.data.shape


def _open_fits(path):
    path = os.fspath(path)
    if not os.path.exists(path):
        raise DataError(f"{path}: file not found")
    try:
        hdul = fits.open(path, memmap=False)
        hdul.verify("exception")
        return hdul
    except (OSError, ValueError, TypeError, fits.VerifyError) as exc:
        raise DataError(f"{path}: not a readable FITS file ({_first_line(exc)})") from None


def _first_line(exc):
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def _chip_number(header, path, where):
    for key in CHIP_KEYWORDS:
        if key in header:
            try:
                return int(header[key])
            except (TypeError, ValueError):
                raise DataError(f"{path}: {where} has {key} = {header[key]!r}, not a chip number") from None
    return None


def _image_data(pixels, path, where, dtype):
    try:
        if dtype is None:  # the file's float type in native byte order; anything else as float64
            stored = np.dtype(getattr(pixels, "dtype", float))
            dtype = stored.newbyteorder("=") if stored.kind == "f" else np.float64
        data = np.asarray(pixels, dtype=dtype)
    except (OSError, ValueError, TypeError) as exc:
        raise DataError(f"{path}: {where} cannot be read ({_first_line(exc)})") from None
    if data.ndim != 2:
        raise DataError(f"{path}: {where} holds a {data.ndim}-D array, expected a 2-D image")
    return data


def _pixels(hdu, path):
    """An image HDU's pixels, None if it holds none; DataError if they cannot be
    read (a truncated file: the header promises more data than the file holds).
    ksbcore's own row-tiled compressed images are decoded by
    :func:`ksbcore.fitstiles.decompress_rows` (bitwise astropy's, faster)."""
    fast = decompress_rows(hdu)
    if fast is not None:
        return fast
    try:
        return hdu.data if hdu.data is not None and hdu.data.size > 0 else None
    except (OSError, ValueError, TypeError, IndexError) as exc:
        where = f"HDU {hdu.name}" if hdu.name else "an HDU"
        raise DataError(f"{path}: {where} cannot be read, the file is truncated or corrupt "
                        f"({_first_line(exc)})") from None


def read_chip_images(path, chip=None, *, dtype=np.float64):
    """Read the chip images of one exposure.

    Parameters
    ----------
    path : str or Path
        A FITS file: multi-extension with one image HDU per chip (``SCI``
        extensions when present) or a single image.
    chip : int, optional
        Chip number of a single-image file whose header does not say.
    dtype : numpy dtype or None
        The pixels' type (default float64).  None keeps a float file's own
        precision (float32 for WFPC2 data and ksbcore's simulations: half the
        memory of a cached image, and converting it to float64 later is exact);
        other files are read as float64.

    Returns
    -------
    dict of int -> ChipImage
        Keyed by chip number (1-4 for WFPC2), in file order.  Pixel values are
        ``data[y, x]``, of type ``dtype``.

    Raises
    ------
    DataError
        Missing or corrupt file, no image, non-2-D data, a chip number that is
        missing (several images, none labelled) or repeated.
    """
    path = os.fspath(path)
    with warnings.catch_warnings():
        # astropy warns (several lines) about truncated or odd files; what cannot
        # be read becomes one DataError below, what can is read as it is
        warnings.simplefilter("ignore", AstropyUserWarning)
        warnings.simplefilter("ignore", fits.verify.VerifyWarning)
        return _read_chip_images(path, chip, dtype)


def _read_chip_images(path, chip, dtype):
    with _open_fits(path) as hdul:
        pixels = {id(h): p for h in hdul if h.is_image and (p := _pixels(h, path)) is not None}
        hdus = [h for h in hdul if id(h) in pixels]
        sci = [h for h in hdus if h.name == "SCI"]
        hdus = sci or hdus
        if not hdus:
            raise DataError(f"{path}: no image data in any HDU")
        images = {}
        for index, hdu in enumerate(hdus):
            where = f"HDU {hdu.name}[{hdu.ver}]" if hdu.name else f"HDU {index}"
            number = _chip_number(hdu.header, path, where)
            if number is None:
                number = _chip_number(hdul[0].header, path, "primary header") if len(hdus) == 1 else None
            if number is None:
                number = chip if len(hdus) == 1 else None
            if number is None:
                raise DataError(f"{path}: {where} has no {'/'.join(CHIP_KEYWORDS)} keyword to say which chip it is")
            if number in images:
                raise DataError(f"{path}: chip {number} appears twice")
            images[number] = ChipImage(number, _image_data(pixels[id(hdu)], path, where, dtype), hdu.header.copy(), path)
    return images


def write_chip_images(path, images, header=None, compress=False, *, overwrite=False, inputs=()):
    """Write chip images as one multi-extension FITS file.

    Parameters
    ----------
    path : str or Path
        Output file, written atomically (:func:`ksbcore.outputs.write_file`:
        an existing file only with ``overwrite``; never an input in ``inputs``
        or a non-regular file).
    images : dict of int -> 2-D array
        Pixels ``[y, x]`` per chip number.
    header : dict or fits.Header, optional
        Extra cards for the primary header (e.g. ``SIMULATED = True``).
    compress : bool
        Rice tile compression with quantisation level
        :data:`COMPRESSION_QUANTIZE_LEVEL` and subtractive dithering (lossy
        for floats: quantisation noise is sigma/q of the pixel noise).
    """
    primary = fits.PrimaryHDU()
    for key, value in dict(header or {}).items():
        primary.header[key] = value
    hdus = [primary]
    for number, data in images.items():
        data = np.asarray(data, dtype=np.float32)
        if compress:
            hdu = fits.CompImageHDU(data, compression_type="RICE_1",
                                    quantize_level=COMPRESSION_QUANTIZE_LEVEL,
                                    quantize_method=2, dither_seed=number)
        else:
            hdu = fits.ImageHDU(data)
        hdu.header["EXTNAME"] = "SCI"
        hdu.header["EXTVER"] = int(number)
        hdu.header["DETECTOR"] = (int(number), "chip number")
        hdus.append(hdu)
    outputs.write_file(path, lambda tmp: fits.HDUList(hdus).writeto(tmp), overwrite=overwrite, inputs=inputs)


def read_catalogue(path, required=("x", "y"), one_based=False):
    """Read and validate a catalogue (FITS or ECSV).

    Parameters
    ----------
    path : str or Path
        ``.ecsv`` or ``.fits``/``.fit``/``.fits.gz`` table.
    required : sequence of str
        Columns that must be present.
    one_based : bool
        True for catalogues in the 1-based FITS/SExtractor/IRAF convention:
        1 is subtracted from ``x`` and ``y`` and the table's meta says so.

    Returns
    -------
    astropy.table.Table
        ``x, y`` as float64 0-based pixels, ``chip`` as int when present.

    Raises
    ------
    DataError
        Missing or unreadable file, missing or non-numeric columns, non-finite
        positions, non-integer chip numbers.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise DataError(f"{path}: file not found")
    fmt = "ascii.ecsv" if path.lower().endswith(".ecsv") else "fits"
    try:
        table = Table.read(path, format=fmt)
    except Exception as exc:  # astropy raises many types for corrupt files
        raise DataError(f"{path}: not a readable {fmt} table ({_first_line(exc)})") from None
    return validate_catalogue(table, path, required=required, one_based=one_based)


def validate_catalogue(table, name, required=("x", "y"), one_based=False):
    """Validate an in-memory catalogue as :func:`read_catalogue` does.

    ``name`` labels the table in error messages.
    """
    missing = [c for c in required if c not in table.colnames]
    if missing:
        raise DataError(f"{name}: missing column(s) {', '.join(missing)} (has {', '.join(table.colnames) or 'none'})")
    if len(table) == 0:
        raise DataError(f"{name}: has no rows (no objects to measure)")
    table = table.copy()
    for col in ("x", "y", "area", "mag"):
        if col in table.colnames:
            values = table[col]
            if values.dtype.kind not in "iuf":
                raise DataError(f"{name}: column {col} is {values.dtype}, expected numbers")
            table[col] = np.asarray(values, dtype=float)
    if "chip" in table.colnames:
        chip = np.asarray(table["chip"])
        if chip.dtype.kind not in "iu" and not (chip.dtype.kind == "f" and np.all(np.isfinite(chip)) and np.all(chip == np.round(chip))):
            raise DataError(f"{name}: column chip must hold integer chip numbers")
        table["chip"] = chip.astype(int)
    for col in ("x", "y"):
        if col in table.colnames:
            bad = ~np.isfinite(table[col])
            if bad.any():
                rows = np.flatnonzero(bad)
                raise DataError(f"{name}: {bad.sum()} non-finite {col} position(s), first at row {rows[0]}")
    if one_based:
        table["x"] -= 1.0
        table["y"] -= 1.0
        table.meta["converted_from_one_based"] = True
    return table


def check_on_image(table, images, name):
    """Raise DataError if a position lies off its chip image or names a chip
    the images lack.  ``images`` is a dict chip -> ChipImage (or 2-D array)."""
    chips = np.asarray(table["chip"]) if "chip" in table.colnames else np.full(len(table), _only_chip(images, name))
    unknown = sorted(set(np.unique(chips).tolist()) - set(images))
    if unknown:
        raise DataError(f"{name}: chip(s) {unknown} not in the image (has {sorted(images)})")
    x, y = np.asarray(table["x"]), np.asarray(table["y"])
    for number, image in images.items():
        ny, nx = np.shape(getattr(image, "data", image))
        sel = chips == number
        off = sel & ((x < -0.5) | (x > nx - 0.5) | (y < -0.5) | (y > ny - 0.5))
        if off.any():
            row = np.flatnonzero(off)[0]
            raise DataError(f"{name}: {off.sum()} position(s) off chip {number} ({nx} x {ny} px), "
                            f"first at row {row}: ({x[row]:.1f}, {y[row]:.1f}); 1-based catalogue? "
                            "(use one_based=True)")


def _only_chip(images, name):
    if len(images) != 1:
        raise DataError(f"{name}: no chip column, but the image has chips {sorted(images)}")
    return next(iter(images))


def write_table(table, path, *, overwrite=False, inputs=()):
    """Write a table as ECSV (``.ecsv``) or FITS (otherwise), atomically;
    an existing file only with ``overwrite`` (:func:`ksbcore.outputs.write_table`)."""
    return outputs.write_table(table, path, overwrite=overwrite, inputs=inputs)


# --- data sets ---------------------------------------------------------------

#: Environment variable that points ksbcore at the sample data when the
#: package is installed away from its repository.
SAMPLE_DATA_ENV = "KSBCORE_SAMPLE_DATA"


def sample_data_path():
    """The shipped sample data directory, found from any working directory.

    ``$KSBCORE_SAMPLE_DATA`` if set, else ``<repository>/sample_data`` next to
    the installed package (an editable or source install, as the README's).
    """
    override = os.environ.get(SAMPLE_DATA_ENV)
    if override:
        return Path(override)
    return Path(__file__).resolve().parent.parent / "sample_data"


@dataclasses.dataclass(frozen=True)
class FieldSpec:
    """One field of a data set, as the manifest describes it (paths resolved)."""

    name: str
    kind: str
    image: Path
    catalogue: Path
    meta: dict

    def read_images(self, dtype=np.float64):
        """The field's chip images (dict chip -> ChipImage; ``dtype`` as
        :func:`read_chip_images`)."""
        return read_chip_images(self.image, dtype=dtype)

    def read_catalogue(self):
        """The field's validated catalogue, checked against its images' chips."""
        return read_catalogue(self.catalogue, required=("x", "y", "chip"),
                              one_based=self.meta.get("one_based", False))


@dataclasses.dataclass(frozen=True)
class Dataset:
    """A data set directory and its manifest."""

    path: Path
    name: str
    simulated: bool
    description: str
    fields: tuple
    truth: Path | None
    instrument: str = "WFPC2"
    #: One line per unknown manifest key (see :func:`ksbcore.manifest.dataset_warnings`).
    warnings: tuple = ()

    def of_kind(self, kind):
        """The fields of one kind, in manifest order."""
        return [f for f in self.fields if f.kind == kind]

    def field(self, name):
        for f in self.fields:
            if f.name == name:
                return f
        raise DataError(f"{self.path}: no field named {name!r} (has {', '.join(f.name for f in self.fields)})")

    def read_truth(self):
        """The truth shear table, or None when the data set has none."""
        if self.truth is None:
            return None
        return read_catalogue(self.truth, required=("pointing", "chip", "gamma1_true", "gamma2_true"))


def load_dataset(directory):
    """Read a data set's manifest (``dataset.toml``), check it against the
    schema (:mod:`ksbcore.manifest`) and check that its files exist.

    Raises
    ------
    DataError
        Missing directory or manifest, TOML syntax errors, any value of the
        wrong type or outside its allowed values (no coercion), repeated field
        names or pointing labels, missing image, catalogue or truth files; one
        line naming the manifest, the field and the key.
    """
    if not isinstance(directory, (str, os.PathLike)):
        raise DataError(f"data set: expected a directory path, got {type(directory).__name__} {directory!r}")
    directory = Path(directory)
    manifest = directory / MANIFEST_NAME
    if not directory.is_dir():
        raise DataError(f"{directory}: data directory not found")
    if not manifest.is_file():
        raise DataError(f"{directory}: no {MANIFEST_NAME} manifest (see the README for its format)")
    try:
        spec = tomllib.loads(manifest.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{manifest}: invalid TOML ({_first_line(exc)})") from None
    except OSError as exc:
        raise DataError(f"{manifest}: cannot be read ({exc.strerror})") from None
    top, entries, notes = parse_manifest(spec, manifest, directory)
    fields = []
    for index, entry in enumerate(entries):
        where = f"{manifest}: field {index + 1} ({entry['name']})"
        for key in ("image", "catalogue"):
            if not entry[key].is_file():
                raise DataError(f"{where}: key {key} file {entry[key]} not found")
        meta = {k: v for k, v in entry.items() if k not in ("name", "kind", "image", "catalogue")}
        fields.append(FieldSpec(entry["name"], entry["kind"], entry["image"], entry["catalogue"], meta))
    truth = top["truth"]
    if truth is not None and not truth.is_file():
        raise DataError(f"{manifest}: key truth file {truth} not found")
    return Dataset(directory, top["name"], top["simulated"], top["description"], tuple(fields), truth,
                   instrument=top["instrument"], warnings=tuple(notes))


def _toml_value(value):
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return repr(float(value))  # nan, inf, -inf and 1e+20 are TOML too
    if isinstance(value, str):
        # JSON's escapes are TOML basic-string escapes; TOML also forbids a raw DEL
        return json.dumps(value, ensure_ascii=False).replace("\x7f", "\\u007f")
    raise DataError(f"manifest value {value!r} is not a string, number or boolean")


def write_manifest(directory, manifest, *, overwrite=False):
    """Write ``dataset.toml`` from a dict: top-level scalars plus a list
    ``fields`` of dicts (see the module docstring for the keys)."""
    lines = [f"{key} = {_toml_value(value)}" for key, value in manifest.items() if key != "fields"]
    for entry in manifest.get("fields", []):
        lines += ["", "[[fields]]"] + [f"{key} = {_toml_value(value)}" for key, value in entry.items()]
    outputs.write_text(Path(directory) / MANIFEST_NAME, "\n".join(lines) + "\n", overwrite=overwrite)
