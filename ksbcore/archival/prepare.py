"""``ksbcore prepare``: archival WFPC2 exposures to a data set.

::

    exposures (+ DQ files) --group by target and filter--> fields
    field --combine CR-splits (crreject), mask DQ--> combined chips
    chip --sky, noise--> --repair pixels sharper than the PSF--> --sep detection (detect)--> detections
    detections --stellar locus (classify), masks--> kinds and flags
    fields --write--> images/, catalogues/, dataset.toml (the README's format)

A field with more stars than galaxies among its detections (a globular cluster) is a
``stars`` field, whose catalogue lists its stars for the PSF model (flagged
ones included: ``select_stars`` rejects them); otherwise it is a
``galaxies`` field, whose catalogue lists the galaxies kept.  Every
detection, kept or not, is in ``catalogues/<field>_detections.ecsv`` with
its class and the reasons (``flags``, :mod:`ksbcore.flags`) it was masked or
rejected.
"""

import dataclasses
import os
import re
import shutil
from pathlib import Path

import numpy as np
from astropy.io import fits
from astropy.table import Table, vstack

from .. import flags as F
from ..errors import DataError
from ..io import load_dataset, write_manifest, write_table
from ..outputs import ResultSet
from .classify import MAX_SHARPNESS, classify, stellar_locus
from .crreject import combine_exposures
from .detect import (DETECT_KERNEL_SIGMA_PX, DETECT_MINAREA, DETECT_THRESH, DETECT_WIDE_KERNEL_SIGMA_PX,
                     DETECT_WIDE_THRESH, detect, sky_and_noise)
from .headers import DQ_BAD, DQ_SATURATED, file_type, read_exposure
from .masks import MASK_BITS, chip_mask, core_pixels, filled_core_flags, masked_fraction, object_flags

__all__ = ["PrepareOptions", "prepare", "find_dq_file", "group_exposures", "sharp_defects", "REJECT_BITS",
           "SCIENCE_MIN_PX"]

#: Flags that keep a detection out of a run catalogue's galaxies (and make a star rejected).
REJECT_BITS = (int(np.bitwise_or.reduce(MASK_BITS)) | F.CLASSIFIED_STAR | F.ARTEFACT | F.SATURATED | F.FAINT
               | F.COSMIC_RAY)
#: Galaxy catalogue magnitude limit (section "Survey Strip": I < 26), in the
#: zero point of the header (no cut without one).
MAG_LIMIT = 26.0
#: Smallest chip side for science: the PSF model needs stars over the chip and
#: the paper's statistics ~100 galaxies per chip (an 800 x 800 chip has ~110).
SCIENCE_MIN_PX = 400
#: Largest offset between exposures of one field, arcsec (dithers of a few
#: pixels are not CR-split pairs: they would need registering first).
POINTING_TOLERANCE_ARCSEC = 0.5


@dataclasses.dataclass(frozen=True)
class PrepareOptions:
    """Options of :func:`prepare` (the CLI's flags)."""

    allow_missing_dq: bool = False
    star_fields: tuple = ()
    galaxy_fields: tuple = ()
    truth: str | None = None
    overwrite: bool = False
    detect_thresh: float = DETECT_THRESH
    detect_minarea: int = DETECT_MINAREA
    detect_kernel_sigma_px: float = DETECT_KERNEL_SIGMA_PX
    detect_wide_kernel_sigma_px: float | None = DETECT_WIDE_KERNEL_SIGMA_PX
    detect_wide_thresh: float = DETECT_WIDE_THRESH
    mag_limit: float = MAG_LIMIT
    pointing_tolerance_arcsec: float = POINTING_TOLERANCE_ARCSEC


def find_dq_file(path):
    """The data-quality file next to a science file (``c0m`` -> ``c1m``,
    ``c0f`` -> ``c1f``), or None."""
    name = os.path.basename(path)
    for sci, dq in (("c0m", "c1m"), ("c0f", "c1f"), ("C0M", "C1M"), ("C0F", "C1F")):
        if sci in name:
            candidate = os.path.join(os.path.dirname(path), name.replace(sci, dq))
            if os.path.isfile(candidate):
                return candidate
    return None


def _expected_dq_name(path):
    name = os.path.basename(path)
    for sci, dq in (("c0m", "c1m"), ("c0f", "c1f")):
        if sci in name.lower():
            i = name.lower().index(sci)
            return name[:i] + dq + name[i + 3:]
    return "its _c1m/_c1f data-quality file"


def read_inputs(paths, allow_missing_dq=False):
    """Read every science exposure with its DQ file (given among ``paths``
    or found beside it).  Returns the list of :class:`~.headers.Exposure`."""
    science, dq_files = [], {}
    for path in paths:
        path = str(path)
        if not os.path.isfile(path):
            raise DataError(f"{path}: file not found")
        if file_type(path) == "SDQ":
            with fits.open(path, memmap=False) as hdul:
                dq_files[str(hdul[0].header.get("ROOTNAME", "")).strip().upper()] = path
        else:
            science.append(path)
    if not science:
        raise DataError("no science exposures among the inputs (only data-quality files)")
    exposures = []
    for path in science:
        with fits.open(path, memmap=False) as hdul:
            root = str(hdul[0].header.get("ROOTNAME", "")).strip().upper()
            if not root and len(hdul) > 1:
                root = str(hdul[1].header.get("ROOTNAME", "")).strip().upper()
        dq = dq_files.get(root) or find_dq_file(path)
        if dq is None and not allow_missing_dq:
            raise DataError(f"{path}: no data-quality file ({_expected_dq_name(path)}); pass --no-dq to go on "
                            "without one (bad pixels then go unmasked and every object is flagged NO_DQ_FILE)")
        exposures.append(read_exposure(path, dq))
    return exposures


def _separation_arcsec(a, b):
    (ra1, dec1), (ra2, dec2) = a, b
    d = np.deg2rad
    cos = np.sin(d(dec1)) * np.sin(d(dec2)) + np.cos(d(dec1)) * np.cos(d(dec2)) * np.cos(d(ra1 - ra2))
    return float(np.rad2deg(np.arccos(np.clip(cos, -1, 1))) * 3600.0)


def _field_name(exposure):
    if exposure.target:
        return re.sub(r"[^A-Za-z0-9_.+-]", "_", exposure.target)
    return exposure.rootname


def group_exposures(exposures, tolerance_arcsec=POINTING_TOLERANCE_ARCSEC):
    """Group exposures into fields by target (``TARGNAME``, else pointing)
    and filter; every exposure of a field must point within
    ``tolerance_arcsec`` of the first and have the same chips and shapes.

    Returns
    -------
    dict of (name, filter) -> list of Exposure
        Ordered by first appearance; a name gets ``_FILTER`` appended when
        one target has several filters.
    """
    groups = {}
    for exposure in exposures:
        key = (_field_name(exposure), exposure.filter)
        if not exposure.target:  # no target name: join an untitled group at the same place
            for (name, flt), members in groups.items():
                if flt == exposure.filter and not members[0].target and _separation_arcsec(
                        members[0].reference_sky(), exposure.reference_sky()) <= tolerance_arcsec:
                    key = (name, flt)
                    break
        groups.setdefault(key, []).append(exposure)
    for (name, flt), members in groups.items():
        first = members[0]
        roots = [m.rootname for m in members]
        if len(set(roots)) != len(roots):
            raise DataError(f"field {name} ({flt}): exposure {roots[0]} given twice")
        for other in members[1:]:
            offset = _separation_arcsec(first.reference_sky(), other.reference_sky())
            if not offset <= tolerance_arcsec:
                raise DataError(f"field {name} ({flt}): {first.rootname} and {other.rootname} point {offset:.2f} "
                                f"arcsec apart (more than {tolerance_arcsec}): not a CR-split set")
            if sorted(other.chips) != sorted(first.chips) or any(
                    other.chips[c].shape != first.chips[c].shape for c in first.chips):
                raise DataError(f"field {name} ({flt}): {other.rootname} has other chips or shapes than "
                                f"{first.rootname}")
            if abs(other.gain_e_per_dn - first.gain_e_per_dn) > 1e-6:
                raise DataError(f"field {name} ({flt}): {other.rootname} has ATODGAIN {other.gain_e_per_dn}, "
                                f"{first.rootname} {first.gain_e_per_dn}")
    names = [name for name, _ in groups]
    return {((name if names.count(name) == 1 else f"{name}_{flt}"), flt): members
            for (name, flt), members in groups.items()}


@dataclasses.dataclass
class ChipProduct:
    chip: int
    image: np.ndarray
    header: fits.Header
    sky: float
    noise: float
    detections: Table
    mask: np.ndarray
    n_cosmic: int
    saturated_stars: list


def _combine_chip(members, chip):
    first = members[0]
    data = [m.chips[chip].data for m in members]
    have_dq = all(m.chips[chip].dq is not None for m in members)
    bad = [(m.chips[chip].dq & DQ_BAD) != 0 for m in members] if have_dq else None
    saturated_samples = []
    for m in members:
        level = (m.chips[chip].data >= m.saturation_dn)
        if m.chips[chip].dq is not None:
            level |= (m.chips[chip].dq & DQ_SATURATED) != 0
        saturated_samples.append(level)
    result = combine_exposures(data, [m.exptime_s for m in members], first.gain_e_per_dn,
                               first.read_noise_e(chip), bad=bad)
    # a saturated sample kept (not a cosmic ray) makes the combined pixel saturated
    saturated = np.any(np.stack(saturated_samples) & ~result.cosmic_rays, axis=0) & ~result.no_data
    return result, saturated


def _process_chip(members, chip, options):
    first = members[0]
    result, saturated = _combine_chip(members, chip)
    n_exp = len(members)
    sky, noise = sky_and_noise(result.data, mask=result.no_data | saturated | (result.n_used < n_exp))
    if not np.isfinite(sky):
        sky, noise = sky_and_noise(result.data, mask=result.no_data | saturated)
    if not np.isfinite(sky):
        raise DataError(f"{first.path}: chip {chip} has no usable pixels")
    # pixels with no clean sample: bad in every exposure, or hit by cosmic rays side by side in two
    # (crrej's fallback there is a hit's wing): filled from their neighbours, no weight in detection
    filled = result.no_data | result.coincident
    image = _fill_bad(result.data - sky, filled)
    # hot pixels not in the DQ file (warm pixels: the same in every exposure, so no CR rejection) and
    # double-hit cosmic-ray residuals, repaired before detection: on a galaxy they made it an "artefact"
    defects = sharp_defects(image, noise)
    image = _fill_bad(image, defects)
    # each pixel's noise: where cosmic rays took k of the n exposures, the sum is scaled up from the other
    # n - k and its variance by n / (n - k).  Detection weights them so (ksbcore.archival.detect.snr_map):
    # with one noise for all, noise fluctuations of the rejected pixels passed for sources
    pixel_noise = noise * np.sqrt(n_exp / np.maximum(result.n_used, 1))
    detections, segmentation = detect(image, pixel_noise, mask=filled, exptime_s=result.exptime_s,
                                      zeropoint_mag=first.zeropoint_mag, thresh=options.detect_thresh,
                                      minarea=options.detect_minarea,
                                      kernel_sigma_px=options.detect_kernel_sigma_px, isophote_noise=noise,
                                      wide_kernel_sigma_px=options.detect_wide_kernel_sigma_px,
                                      wide_thresh=options.detect_wide_thresh)
    mask, stars = chip_mask(image.shape, bad=result.no_data, saturated=saturated)
    n = len(detections)
    has_saturated = np.zeros(n, bool)
    ids = np.unique(segmentation[saturated & (segmentation > 0)])
    has_saturated[ids[ids <= n] - 1] = True
    detections["saturated"] = has_saturated
    detections["chip"] = np.full(n, chip)
    x, y = np.asarray(detections["x"], float), np.asarray(detections["y"], float)
    omega = np.maximum(2.0, np.sqrt(np.asarray(detections["area"], float) / np.pi))
    near = object_flags(mask, x, y, np.ceil(2 * omega), bits=(F.NEAR_SATURATED_STAR, F.BLEED_COLUMN,
                                                               F.DIFFRACTION_SPIKE))
    edge = object_flags(mask, x, y, np.ceil(5 * omega), bits=(F.CHIP_EDGE,))
    centre = object_flags(mask, x, y, 0.0, bits=(F.VIGNETTED,))
    flags = near | edge | centre
    # filled pixels of the 3 x 3 core: bad ones and those of coincident cosmic rays; whether they spoil
    # the object depends on its class (.masks.filled_core_flags)
    detections["bad_core"] = core_pixels(result.no_data, x, y)
    detections["coincident_core"] = core_pixels(result.coincident & ~result.no_data, x, y)
    detections["cr_core"] = core_pixels(result.n_used < result.cosmic_rays.shape[0], x, y)
    if np.isfinite(first.zeropoint_mag):
        with np.errstate(invalid="ignore"):
            flags |= np.where(~(np.asarray(detections["mag"], float) < options.mag_limit), F.FAINT, 0)
    if len(members) == 1 and first.ncombine < 2:
        flags |= F.NO_CR_REJECTION
    if first.chips[chip].dq is None:
        flags |= F.NO_DQ_FILE
    detections["flags"] = flags
    header = _output_header(members, chip, sky, noise, result)
    header["NDEFECT"] = (int(defects.sum()), "pixels sharper than the PSF, repaired")
    return ChipProduct(chip, image.astype(np.float32), header, sky, noise, detections, mask,
                       int(result.cosmic_rays.sum()), stars)


#: Pixels brighter than this many sky sigmas and sharper than any source
#: (:func:`sharp_defects`) are repaired as defects.
DEFECT_NSIGMA = 5.0


def sharp_defects(image, noise, nsigma=DEFECT_NSIGMA):
    """Pixels sharper than the PSF: above ``nsigma`` x ``noise`` and holding
    more than :data:`~.classify.MAX_SHARPNESS` of the sum of the 3 x 3 pixels
    about them (the WFPC2 PSF puts at most ~0.5 there, a galaxy less; a hot
    pixel or a cosmic ray left by the rejection ~1).

    Returns
    -------
    ndarray of bool
    """
    ny, nx = image.shape
    padded = np.pad(np.asarray(image, float), 1)
    box = sum(padded[j:j + ny, i:i + nx] for j in range(3) for i in range(3))
    with np.errstate(invalid="ignore", divide="ignore"):
        return (image > nsigma * noise) & (box > 0) & (image / box > MAX_SHARPNESS)


def _fill_bad(image, bad, passes=4):
    """Bad pixels replaced by the mean of their good 8-neighbours (IRAF
    ``fixpix``-like), repeated so short runs fill from their edges; any left
    (large holes) are 0, the sky.  Objects with filled pixels in their 3 x 3
    core are flagged (:func:`.masks.filled_core_flags`)."""
    image = np.where(bad, 0.0, image)
    todo = np.asarray(bad, bool).copy()
    ny, nx = image.shape
    for _ in range(passes):
        if not todo.any():
            break
        good = (~todo).astype(float)
        pv, pg = np.pad(image * good, 1), np.pad(good, 1)
        total = sum(pv[j:j + ny, i:i + nx] for j in range(3) for i in range(3))
        count = sum(pg[j:j + ny, i:i + nx] for j in range(3) for i in range(3))
        fill = todo & (count > 0)
        image[fill] = total[fill] / count[fill]
        todo &= ~fill
    return image


#: A compact detection (r50 within this of the stellar locus, px) whose core
#: comes mostly from one exposure (at least 5 of 9 core pixels rejected in
#: another) is taken for the residual of cosmic rays that hit both exposures
#: at the same place: with two exposures nothing else can tell them apart.
#: (Only below the locus, "sharper than the PSF", let 38 more non-sources
#: into the simulated strip's catalogues and saved one of the 16 scored
#: galaxies flagged COSMIC_RAY: benchmarks/archival.py.)
CR_RESIDUAL_R50_PX = 0.4
CR_RESIDUAL_CORE_PIXELS = 5


_WCS_KEYS = ("CRVAL1", "CRVAL2", "CRPIX1", "CRPIX2", "CD1_1", "CD1_2", "CD2_1", "CD2_2", "ORIENTAT")


def _output_header(members, chip, sky, noise, result):
    first = members[0]
    source = first.chips[chip].header
    h = fits.Header()
    h["EXTNAME"] = "SCI"
    h["DETECTOR"] = (int(chip), "CCD detector: PC 1, WFC 2-4")
    for key in _WCS_KEYS:
        if key in source:
            h[key] = (source[key], source.comments[key])
    if "CRVAL1" in source:
        h["CTYPE1"], h["CTYPE2"] = "RA---TAN", "DEC--TAN"
    h["BUNIT"] = ("DN", "in the total exposure time, sky subtracted")
    h["EXPTIME"] = (result.exptime_s, "total exposure time, s")
    h["NCOMBINE"] = (sum(m.ncombine for m in members), "exposures combined")
    h["ATODGAIN"] = (first.gain_e_per_dn, "electrons per DN")
    h["RDNOISE"] = (result.read_noise_dn * first.gain_e_per_dn, "read noise of the sum, e-")
    h["SKYLEVEL"] = (sky, "sky subtracted, DN")
    h["SKYSIGMA"] = (noise, "pixel noise rms (all exposures used), DN")
    h["SATURATE"] = (len(members) * first.saturation_dn - sky, "saturation of this image, DN")
    h["FILTNAM1"] = first.filter
    h["ROOTNAME"] = ",".join(m.rootname for m in members)[:68]
    if np.isfinite(first.zeropoint_mag):
        h["MAGZERO"] = (first.zeropoint_mag, "ST mag of 1 DN/s, from PHOTFLAM, PHOTZPT")
    return h


def _classify_field(chips):
    """Classes for every detection of a field, on one locus for the field."""
    table = vstack([c.detections for c in chips], metadata_conflicts="silent") if chips else Table()
    if len(table) == 0:
        return None
    locus = stellar_locus(table["r50"], table["snr"], table["saturated"])
    for c in chips:
        kind, flags, _ = classify(c.detections["r50"], c.detections["snr"], c.detections["saturated"], locus,
                                  sharp=c.detections["sharp"] if "sharp" in c.detections.colnames else None)
        c.detections["kind"] = kind
        flags = flags | filled_core_flags(c.detections, kind)
        if locus.n > 0 and "cr_core" in c.detections.colnames:
            with np.errstate(invalid="ignore"):
                residual = (np.asarray(c.detections["cr_core"]) >= CR_RESIDUAL_CORE_PIXELS) \
                    & (np.asarray(c.detections["r50"], float) < locus.r50 + CR_RESIDUAL_R50_PX) & (kind != "star")
            flags = flags | np.where(residual, F.COSMIC_RAY, 0)
        c.detections["flags"] = np.asarray(c.detections["flags"], np.int64) | flags
    return locus


def _field_kind(name, chips, options):
    if name in options.star_fields:
        return "stars"
    if name in options.galaxy_fields:
        return "galaxies"
    kinds = np.concatenate([np.asarray(c.detections["kind"]).astype(str) for c in chips]) if chips else np.zeros(0)
    return "stars" if np.sum(kinds == "star") > np.sum(kinds == "galaxy") else "galaxies"


@dataclasses.dataclass
class FieldProduct:
    name: str
    filter: str
    kind: str
    members: list
    chips: list
    locus: object


def process_field(name, filter_name, members, options=PrepareOptions()):
    """One field from its exposures to classified, flagged detections."""
    chips = [_process_chip(members, chip, options) for chip in sorted(members[0].chips)]
    locus = _classify_field(chips)
    for c in chips:
        n = len(c.detections)
        c.detections["id"] = np.arange(n) + 100000 * c.chip
        if "kind" not in c.detections.colnames:
            c.detections["kind"] = np.zeros(n, "<U8")
    return FieldProduct(name, filter_name, _field_kind(name, chips, options), members, chips, locus)


def _flag_names(values):
    return np.array([",".join(F.describe(v)) for v in values]) if len(values) else np.zeros(0, "<U1")


def _write_field(root, field, index, options):
    stem = f"{index:02d}_{field.name}"
    image_rel, cat_rel, det_rel = f"images/{stem}.fits", f"catalogues/{stem}.ecsv", f"catalogues/{stem}_detections.ecsv"
    primary = fits.PrimaryHDU()
    primary.header["INSTRUME"] = "WFPC2"
    primary.header["FIELD"] = field.name
    primary.header["ORIGIN"] = "ksbcore prepare"
    if any(m.simulated for m in field.members):
        primary.header["SIMULATE"] = (True, "from simulated exposures, NOT HST data")
    hdus = [primary] + [fits.ImageHDU(c.image, header=c.header) for c in field.chips]
    for k, hdu in enumerate(hdus[1:]):
        hdu.header["EXTVER"] = k + 1
    (root / "images").mkdir(parents=True, exist_ok=True)
    fits.HDUList(hdus).writeto(root / image_rel)
    detections = vstack([c.detections for c in field.chips], metadata_conflicts="silent")
    if len(detections) == 0:
        detections = Table(names=("id", "chip", "x", "y", "area", "mag", "kind", "flags"),
                           dtype=(int, int, float, float, int, float, "<U8", np.int64))
    detections["flag_names"] = _flag_names(detections["flags"])
    order = ["id", "chip", "x", "y", "area", "mag", "kind", "flags", "flag_names"]
    detections = detections[order + [c for c in detections.colnames if c not in order]]
    detections.meta["description"] = (f"every sep detection of field {field.name}; kind and flags "
                                      "(ksbcore.flags) say why each was kept, masked or rejected")
    write_table(detections, root / det_rel)
    kind = np.asarray(detections["kind"]).astype(str)
    flags = np.asarray(detections["flags"], np.int64)
    if field.kind == "stars":
        rows = detections[kind == "star"]
        cat = Table({"id": rows["id"], "chip": rows["chip"], "x": rows["x"], "y": rows["y"], "mag": rows["mag"],
                     "saturated": rows["saturated"] if "saturated" in rows.colnames else np.zeros(len(rows), bool),
                     "flags": np.asarray(rows["flags"], np.int64) & (REJECT_BITS & ~F.CLASSIFIED_STAR)})
    else:
        rows = detections[(kind == "galaxy") & ((flags & REJECT_BITS) == 0)]
        cat = Table({"id": rows["id"], "chip": rows["chip"], "x": rows["x"], "y": rows["y"], "area": rows["area"],
                     "mag": rows["mag"]})
    write_table(cat, root / cat_rel)
    first = field.members[0]
    entry = {"name": field.name, "kind": field.kind, "image": image_rel, "catalogue": cat_rel,
             "detections": det_rel, "filter": field.filter, "n_exposures": len(field.members),
             "exposures": ",".join(m.rootname for m in field.members),
             "cr_rejected": len(field.members) > 1 or first.ncombine > 1, "dq_file": all(bool(m.dq_path) for m in field.members),
             "exptime_s": float(sum(m.exptime_s for m in field.members)),
             "gain_e_per_dn": float(first.gain_e_per_dn),
             "saturation_dn": float(min(c.header["SATURATE"] for c in field.chips)) if field.chips else 0.0,
             "units": "DN in the total exposure time, sky subtracted"}
    if field.kind == "galaxies":
        entry["pointing"] = field.name
    if np.isfinite(first.zeropoint_mag):
        entry["zeropoint_mag"] = float(first.zeropoint_mag)
    if field.chips:  # means over the chips; each chip's own in its header (SKYLEVEL, SKYSIGMA, RDNOISE)
        entry["sky_dn"] = float(np.mean([c.sky for c in field.chips]))
        entry["sky_sigma_dn"] = float(np.mean([c.noise for c in field.chips]))
        entry["read_noise_e"] = float(np.mean([c.header["RDNOISE"] for c in field.chips]))
    entry["mag_limit"] = float(options.mag_limit)
    wide = (f" plus {options.detect_wide_thresh} sigma of that through a Gaussian of sigma "
            f"{options.detect_wide_kernel_sigma_px} px outside those" if options.detect_wide_kernel_sigma_px else "")
    entry["detection"] = (f"ksbcore prepare: sep, {options.detect_thresh} sigma of the matched-filter S/N map through "
                          f"a Gaussian of sigma {options.detect_kernel_sigma_px} px{wide}, "
                          f"{options.detect_minarea} px, deblended; area at the 1.5 sigma isophote")
    return entry, len(cat)


def prepare(paths, out, options=PrepareOptions(), say=print):
    """Prepare a data set from archival WFPC2 exposures (``ksbcore prepare``).

    Parameters
    ----------
    paths : sequence of str
        Science exposures (and, optionally, their DQ files).
    out : str or Path
        Data set directory to write (``dataset.toml``, ``images/``,
        ``catalogues/``).
    options : PrepareOptions
    say : callable
        Receives each line of the summary.

    Returns
    -------
    list of FieldProduct
    """
    out = Path(out)
    if options.truth is not None and not Path(options.truth).is_file():
        raise DataError(f"{options.truth}: truth table not found")
    # checked and locked before any work; written as one unit (ksbcore.outputs.ResultSet)
    with ResultSet(out, kind="ksbcore prepare", overwrite=options.overwrite, inputs=paths,
                   recognise=_is_prepared_dataset, record=False) as result_set:
        exposures = read_inputs(paths, options.allow_missing_dq)
        groups = group_exposures(exposures, options.pointing_tolerance_arcsec)
        fields = [process_field(name, flt, members, options) for (name, flt), members in groups.items()]
        tmp = result_set.directory
        entries, kept = [], []
        for index, field in enumerate(fields, start=1):
            entry, n = _write_field(tmp, field, index, options)
            entries.append(entry)
            kept.append(n)
        simulated = any(e.simulated for e in exposures)
        manifest = {"name": f"prepared from {len(exposures)} WFPC2 exposure(s)", "simulated": simulated,
                    "description": (_PREPARED + ("SIMULATED exposures (not HST data)" if simulated
                                                 else "WFPC2 exposures"))}
        if options.truth is not None:
            (tmp / "truth").mkdir(exist_ok=True)
            shutil.copyfile(options.truth, tmp / "truth" / "shear_truth.ecsv")
            manifest["truth"] = "truth/shear_truth.ecsv"
        manifest["fields"] = entries
        write_manifest(tmp, manifest)
    for line in summary_lines(exposures, fields, kept, out):
        say(line)
    return fields


_PREPARED = "prepared by ksbcore prepare from "


def _is_prepared_dataset(directory):
    """True for a data set this command wrote (``--overwrite`` may replace it; nothing else)."""
    try:
        return load_dataset(directory).description.startswith(_PREPARED)
    except DataError:
        return False


def summary_lines(exposures, fields, kept, out):
    """The one-screen summary of a prepared data set."""
    lines = [f"prepared {out}: {len(exposures)} exposure(s) in {len(fields)} field(s)"
             + (" -- SIMULATED, not HST data" if any(e.simulated for e in exposures) else "")]
    small = False
    for field, n_kept in zip(fields, kept):
        det = [c.detections for c in field.chips]
        kinds = np.concatenate([np.asarray(d["kind"]).astype(str) for d in det]) if det else np.zeros(0)
        area = np.mean([masked_fraction(c.mask) for c in field.chips]) if field.chips else 0.0
        shape = field.chips[0].image.shape if field.chips else (0, 0)
        cosmic = sum(c.n_cosmic for c in field.chips)
        locus = (f"stellar locus r50 = {field.locus.r50:.2f} +- {field.locus.width:.2f} px ({field.locus.n})"
                 if field.locus is not None and field.locus.n else "no stellar locus found")
        lines.append(f"  {field.name} [{field.filter}, {field.kind}]: {len(field.members)} exposure(s), "
                     f"chips {[c.chip for c in field.chips]} of {shape[1]} x {shape[0]} px, "
                     f"{cosmic} cosmic-ray pixels rejected")
        lines.append(f"    {kinds.size} detections: {np.sum(kinds == 'star')} stars, {np.sum(kinds == 'galaxy')} "
                     f"galaxies, {np.sum(kinds == 'artefact')} artefacts; {n_kept} in the catalogue; "
                     f"{100 * area:.0f}% of the area masked; {locus}")
        if len(field.members) == 1 and field.members[0].ncombine > 1:
            lines.append(f"    one image, already combined from {field.members[0].ncombine} exposures "
                         "(NCOMBINE): no cosmic-ray rejection needed")
        elif len(field.members) == 1:
            lines.append(f"    warning: one exposure ({field.members[0].rootname}): no cosmic-ray rejection "
                         "possible; objects flagged NO_CR_REJECTION")
        if not all(m.dq_path for m in field.members):
            lines.append("    warning: no data-quality file: bad pixels unmasked; objects flagged NO_DQ_FILE")
        if field.members[0].mode == "AREA":
            lines.append("    warning: MODE = AREA (2 x 2 binned pixels): the camera distortion and PSF of "
                         "ksbcore are for full-resolution pixels")
        if not np.isfinite(field.members[0].zeropoint_mag):
            lines.append("    warning: PHOTFLAM is 0: no photometric zero point, magnitudes are instrumental")
        if min(shape) < SCIENCE_MIN_PX:
            small = True
            lines.append(f"    too small for science: {shape[1]} x {shape[0]} px chips (a WFPC2 chip is 800 x 800; "
                         f"at least {SCIENCE_MIN_PX} px a side are needed for a PSF model and per-chip statistics)")
    kinds = [f.kind for f in fields]
    if "stars" not in kinds:
        lines.append("  note: no star field: `ksbcore run` needs one for the PSF model "
                     "(force one with --stars NAME)")
    if not small:
        lines.append(f"  next: ksbcore run --data {out} --out RESULTS")
    return lines
