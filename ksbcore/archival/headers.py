"""WFPC2 header keywords: what they mean and how ksbcore reads them.

Every keyword :mod:`ksbcore.archival` relies on is listed in :data:`KEYWORDS`
with its meaning, as the real archival products state it (the comments below
are those of the real WFPC2 exposure U2EQ0201T shipped with astropy as
``astropy/io/fits/tests/data/test0.fits``, a c0h/c0f file converted to
multi-extension FITS: a primary header with the exposure's keywords and one
``SCI`` extension per chip with ``INHERIT = T``).  ``tests/test_archival_headers.py``
checks each one against that file.

Science and data-quality files
    A science file (``c0m``/``c0f``, ``FILETYPE = 'SCI'``) holds calibrated
    DN; its data-quality file (``c1m``/``c1f``, ``FILETYPE = 'SDQ'``) holds,
    per pixel, the sum of the bits of :data:`DQ_BITS` (0 = good).  They share
    ``ROOTNAME``.

Noise model
    Headers give the gain (``ATODGAIN``, e-/DN) but no read noise; the read
    noise of each chip at each gain setting is :data:`READ_NOISE_E`.
"""

import dataclasses

import numpy as np
from astropy.io import fits
from astropy.wcs import WCS

from ..errors import DataError

__all__ = ["KEYWORDS", "DQ_BITS", "DQ_BAD", "DQ_SATURATED", "READ_NOISE_E", "ChipHeader", "Exposure",
           "merged_header", "read_exposure", "chip_wcs", "STMAG_ZEROPOINT"]

#: Keyword -> (header, meaning).  "primary": the exposure's header;
#: "SCI": each chip's extension (which inherits the primary).
KEYWORDS = {
    "INSTRUME": ("primary", "identifier for instrument used to acquire data ('WFPC2')"),
    "ROOTNAME": ("primary", "rootname of the observation set (one exposure, e.g. U2EQ0201T)"),
    "FILETYPE": ("primary", "shp, ext, edq, sdq, sci: 'SCI' science data, 'SDQ' its data-quality file"),
    "MODE": ("primary", "instr. mode: FULL (full resolution), AREA (area integration: 2 x 2 binned pixels)"),
    "FILTNAM1": ("primary", "first filter name (e.g. F814W)"),
    "FILTNAM2": ("primary", "second filter name (blank when one filter)"),
    "ATODGAIN": ("primary", "analog to digital gain, electrons per DN (7 or 15)"),
    "SATURATE": ("primary", "data value at which saturation occurs, DN (4095: the 12-bit ADC)"),
    "EXPTIME": ("primary", "exposure duration, seconds"),
    "EXPSTART": ("primary", "exposure start time, Modified Julian Date"),
    "PA_V3": ("primary", "position angle of the V3 axis of HST, degrees"),
    "TARGNAME": ("primary", "proposer's target name (absent from the cut test file)"),
    "DETECTOR": ("SCI", "CCD detector: PC 1, WFC 2-4"),
    "CRVAL1": ("SCI", "right ascension of the reference pixel, degrees"),
    "CRVAL2": ("SCI", "declination of the reference pixel, degrees"),
    "CRPIX1": ("SCI", "x-coordinate of the reference pixel (1-based)"),
    "CRPIX2": ("SCI", "y-coordinate of the reference pixel (1-based)"),
    "CD1_1": ("SCI", "partial of the right ascension w.r.t. x, degrees per pixel"),
    "CD1_2": ("SCI", "partial of the right ascension w.r.t. y"),
    "CD2_1": ("SCI", "partial of the declination w.r.t. x"),
    "CD2_2": ("SCI", "partial of the declination w.r.t. y"),
    "PHOTFLAM": ("SCI", "inverse sensitivity, erg/s/cm^2/A per DN/s (0 when not computed)"),
    "PHOTZPT": ("SCI", "ST magnitude zero point (-21.10)"),
    "BACKGRND": ("SCI", "estimated background level, DN"),
    "NCOMBINE": ("primary", "exposures already combined into this image (a CR-rejected product; absent: 1)"),
}

#: Data-quality bits of WFPC2 ``c1m``/``c1f`` files, as the SCI header of
#: the real file counts them (SOFTERRS ... OVERLAP).
DQ_BITS = {
    1: "soft error (Reed-Solomon decoding)",
    2: "calibration defect",
    4: "static (permanent camera) defect",
    8: "A-to-D saturated",
    16: "data lost",
    32: "generic bad pixel",
    64: "image overlap",
}
#: Bits whose pixels are not used.  Bit 64 (image overlap) marks the
#: pyramid's shadow, which :mod:`.masks` handles on its own.
DQ_BAD = 1 | 2 | 4 | 16 | 32
#: The A-to-D saturation bit: the pixel is used to find saturated stars.
DQ_SATURATED = 8

#: Read noise, electrons, by (ATODGAIN setting, chip): the WFPC2 Instrument
#: Handbook's CCD table (gain 7: PC1 5.24, WF2 5.51, WF3 5.22, WF4 5.19;
#: gain 15: 7.02, 7.84, 6.99, 8.32).  Headers carry no read noise.
READ_NOISE_E = {
    7: {1: 5.24, 2: 5.51, 3: 5.22, 4: 5.19},
    15: {1: 7.02, 2: 7.84, 3: 6.99, 4: 8.32},
}

#: ST magnitude of a source of 1 DN/s: ``-2.5 log10(PHOTFLAM) + PHOTZPT``.
STMAG_ZEROPOINT = "-2.5 log10(PHOTFLAM) + PHOTZPT"


@dataclasses.dataclass(frozen=True)
class ChipHeader:
    """One chip's pixels and the facts of its header.

    ``data`` is DN per exposure, ``data[y, x]``; ``dq`` the data-quality
    bits (None without a data-quality file); ``header`` the merged
    primary + SCI header.
    """

    chip: int
    data: np.ndarray
    dq: np.ndarray | None
    header: fits.Header

    @property
    def shape(self):
        return self.data.shape


@dataclasses.dataclass(frozen=True)
class Exposure:
    """One WFPC2 exposure as read from its science (and data-quality) file."""

    path: str
    dq_path: str | None
    rootname: str
    target: str
    filter: str
    exptime_s: float
    expstart_mjd: float
    gain_e_per_dn: float
    saturation_dn: float
    zeropoint_mag: float
    mode: str
    ncombine: int
    simulated: bool
    chips: dict

    def read_noise_e(self, chip):
        """Read noise of ``chip`` at this exposure's gain, electrons."""
        table = READ_NOISE_E.get(int(round(self.gain_e_per_dn)))
        if table is None:
            raise DataError(f"{self.path}: ATODGAIN = {self.gain_e_per_dn} is not a WFPC2 gain setting (7 or 15)")
        return table[int(chip)]

    def reference_sky(self):
        """(RA, Dec) in degrees of the first chip's reference pixel."""
        first = self.chips[min(self.chips)].header
        return float(first.get("CRVAL1", np.nan)), float(first.get("CRVAL2", np.nan))


def merged_header(primary, extension):
    """The primary header's cards overridden by the extension's, as
    ``INHERIT = T`` means."""
    merged = fits.Header()
    for card in primary.cards:
        if card.keyword and card.keyword not in ("COMMENT", "HISTORY", ""):
            merged[card.keyword] = (card.value, card.comment)
    for card in extension.cards:
        if card.keyword and card.keyword not in ("COMMENT", "HISTORY", "", "XTENSION", "PCOUNT", "GCOUNT"):
            merged[card.keyword] = (card.value, card.comment)
    return merged


def _number(header, key, path, default=None):
    if key not in header:
        if default is not None:
            return default
        raise DataError(f"{path}: header lacks {key} ({KEYWORDS.get(key, ('', ''))[1]})")
    try:
        return float(header[key])
    except (TypeError, ValueError):
        raise DataError(f"{path}: header {key} = {header[key]!r} is not a number") from None


def _chip_hdus(hdul, path):
    hdus = [h for h in hdul if h.is_image and h.data is not None and h.data.size > 0]
    sci = [h for h in hdus if h.name == "SCI"] or hdus
    if not sci:
        raise DataError(f"{path}: no image extension")
    out = {}
    for hdu in sci:
        header = merged_header(hdul[0].header, hdu.header)
        if "DETECTOR" not in header:
            raise DataError(f"{path}: extension {hdu.name},{hdu.ver} has no DETECTOR keyword (chip number)")
        chip = int(header["DETECTOR"])
        if chip not in (1, 2, 3, 4):
            raise DataError(f"{path}: DETECTOR = {chip}, not a WFPC2 chip (1-4)")
        if chip in out:
            raise DataError(f"{path}: chip {chip} appears twice")
        if hdu.data.ndim != 2:
            raise DataError(f"{path}: chip {chip} holds a {hdu.data.ndim}-D array, expected 2-D")
        out[chip] = (hdu, header)
    return out


def _open(path):
    try:
        return fits.open(path, memmap=False)
    except FileNotFoundError:
        raise DataError(f"{path}: file not found") from None
    except (OSError, ValueError, TypeError) as exc:
        raise DataError(f"{path}: not a readable FITS file ({str(exc).splitlines()[0] if str(exc) else exc})") \
            from None


def _wfpc2_file_type(primary, path):
    """``FILETYPE`` ('SCI' or 'SDQ') of a primary header; DataError if not WFPC2."""
    instrument = str(primary.get("INSTRUME", "")).strip()
    if instrument != "WFPC2":
        what = f"INSTRUME = {instrument!r}" if instrument else "no INSTRUME keyword"
        raise DataError(f"{path}: not a WFPC2 file ({what})")
    return str(primary.get("FILETYPE", "SCI")).strip().upper()


def file_type(path):
    """``FILETYPE`` of a WFPC2 file ('SCI' or 'SDQ'); DataError if not WFPC2."""
    with _open(path) as hdul:
        return _wfpc2_file_type(hdul[0].header, path)


def read_exposure(path, dq_path=None):
    """Read one WFPC2 exposure (science file and, if given, its DQ file).

    Parameters
    ----------
    path : str
        Multi-extension FITS, one ``SCI`` extension per chip with
        ``DETECTOR`` (``c0m``/``c0f`` converted to MEF).
    dq_path : str, optional
        Its data-quality file (``c1m``/``c1f``): same chips and shapes.

    Returns
    -------
    Exposure

    Raises
    ------
    DataError
        Not WFPC2, no chips, a keyword missing or not a number, a DQ file of
        another exposure or other chips.
    """
    path = str(path)
    with _open(path) as hdul:
        primary = hdul[0].header
        kind = _wfpc2_file_type(primary, path)
        if kind == "SDQ":
            raise DataError(f"{path}: a data-quality file (FILETYPE = 'SDQ'), not a science exposure")
        chips = {c: (np.asarray(h.data, dtype=np.float64), header) for c, (h, header) in _chip_hdus(hdul, path).items()}
    head = next(iter(chips.values()))[1]
    rootname = str(head.get("ROOTNAME", "")).strip().upper() or path
    dq = {}
    if dq_path is not None:
        with _open(dq_path) as hdul:
            root = str(hdul[0].header.get("ROOTNAME", rootname)).strip().upper()
            if root != rootname:
                raise DataError(f"{dq_path}: data-quality file of {root}, not of {rootname} ({path})")
            for c, (h, _) in _chip_hdus(hdul, dq_path).items():
                dq[c] = np.asarray(h.data).astype(np.int64)
        missing = sorted(set(chips) - set(dq))
        if missing:
            raise DataError(f"{dq_path}: no data-quality extension for chip(s) {missing}")
        for c in chips:
            if dq[c].shape != chips[c][0].shape:
                raise DataError(f"{dq_path}: chip {c} is {dq[c].shape}, the science image {chips[c][0].shape}")
    photflam = _number(head, "PHOTFLAM", path, default=0.0)
    photzpt = _number(head, "PHOTZPT", path, default=-21.10)
    zeropoint = -2.5 * np.log10(photflam) + photzpt if photflam > 0 else float("nan")
    filters = [str(head.get(k, "")).strip() for k in ("FILTNAM1", "FILTNAM2")]
    return Exposure(
        path=path, dq_path=None if dq_path is None else str(dq_path), rootname=rootname,
        target=str(head.get("TARGNAME", "")).strip(),
        filter="+".join(f for f in filters if f) or "CLEAR",
        exptime_s=_number(head, "EXPTIME", path), expstart_mjd=_number(head, "EXPSTART", path, default=np.nan),
        gain_e_per_dn=_number(head, "ATODGAIN", path), saturation_dn=_number(head, "SATURATE", path, default=4095.0),
        zeropoint_mag=float(zeropoint), mode=str(head.get("MODE", "FULL")).strip().upper(),
        ncombine=int(_number(head, "NCOMBINE", path, default=1)), simulated=bool(head.get("SIMULATE", False)),
        chips={c: ChipHeader(c, data, dq.get(c), header) for c, (data, header) in chips.items()})


def chip_wcs(header):
    """The chip's tangent-plane WCS from ``CRVAL``, ``CRPIX`` and ``CD``.

    Archival WFPC2 headers give the reference point and the CD matrix of a
    gnomonic projection; ``CTYPE`` is ``RA---TAN``/``DEC--TAN`` in pipeline
    products but may be missing or non-celestial in cut files (test0.fits has
    'UNITLESS'), so the projection is set here.  None if a keyword is missing.
    """
    keys = ("CRVAL1", "CRVAL2", "CRPIX1", "CRPIX2", "CD1_1", "CD1_2", "CD2_1", "CD2_2")
    if any(k not in header for k in keys):
        return None
    w = WCS(naxis=2)
    w.wcs.ctype = ["RA---TAN", "DEC--TAN"]
    w.wcs.crval = [float(header["CRVAL1"]), float(header["CRVAL2"])]
    w.wcs.crpix = [float(header["CRPIX1"]), float(header["CRPIX2"])]
    w.wcs.cd = [[float(header["CD1_1"]), float(header["CD1_2"])], [float(header["CD2_1"]), float(header["CD2_2"])]]
    return w
