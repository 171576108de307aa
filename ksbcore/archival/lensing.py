"""The per-galaxy shear catalogue a lensing analysis reads (``shear_catalogue.fits``).

One FITS table for the whole data set, one row per galaxy of the corrected
catalogue (none dropped: unusable ones have ``weight = 0`` and their
``flags``), with units and a description on every column:

``ra, dec`` (deg)
    From the chip's header WCS (``CRVAL``, ``CRPIX``, ``CD``, a tangent
    projection) at the galaxy's position corrected for the camera distortion
    (:func:`ksbcore.wfpc2.corrected_position`, the solution the shapes were
    corrected with), so positions and shapes are in the same undistorted
    frame.  Absent when the images carry no WCS (the simulated sample data).
``gamma1, gamma2``
    Per-galaxy shear estimate ``e / G`` (eq:gamma_epsilon) with ``e`` the
    fully corrected ellipticity (stage d,a,i) and ``G`` the shear
    susceptibility (eq:epsilon_gamma) of its subsample (``small`` or
    ``large``, over the whole data set), rotated from the chip frame to the
    sky: ``gamma1 > 0`` elongated east-west, ``gamma2 > 0`` along the
    north-east/south-west diagonal (axes east, north: the convention of
    TreeCorr's ``g1, g2`` for ``ra, dec`` catalogues; ``flip_g2`` flips it).
    ``gamma1_chip, gamma2_chip`` are the same in chip pixels (x, y).
``gamma_err, weight``
    ``gamma_err^2 = (sigma_SN^2 + sigma_i^2) / G^2`` per component: the
    shape noise ``sigma_SN`` (the variance of the large galaxies' ``e``, the
    best measured, less their mean measurement variance; the corrected ``e``
    estimates the intrinsic shape at every size) and the galaxy's
    measurement error (pixel noise, ``e1_err, e2_err``, scaled by the
    corrections' amplification of its subsample, rms(e_dai) / rms(e_raw)); ``weight =
    1 / gamma_err^2`` (inverse variance), 0 for galaxies outside the shear
    sample (flagged, ``|e| >= e_max``, or in neither subsample).

Read it with TreeCorr::

    import treecorr
    cat = treecorr.Catalog("shear_catalogue.fits", ra_col="ra", dec_col="dec", ra_units="deg",
                           dec_units="deg", g1_col="gamma1", g2_col="gamma2", w_col="weight")
"""

import numpy as np
from astropy.io import fits
from astropy.table import Table

from .. import flags as F
from .. import wfpc2
from ..noise_bias import bias_columns, in_effect
from ..selection_response import sample_response
from ..shear import shear
from .headers import chip_wcs

__all__ = ["shear_catalogue", "write_shear_catalogue", "sky_positions", "COLUMNS", "FILE_NAME"]

FILE_NAME = "shear_catalogue.fits"

#: name -> (unit, description)
COLUMNS = {
    "pointing": ("", "pointing (field) label"),
    "field": ("", "field name in the data set"),
    "id": ("", "catalogue id"),
    "chip": ("", "WFPC2 chip (1 PC1, 2-4 WF2-4)"),
    "x": ("pix", "measured centroid, 0-based column on the chip"),
    "y": ("pix", "measured centroid, 0-based row on the chip"),
    "ra": ("deg", "right ascension of the distortion-corrected position (header WCS)"),
    "dec": ("deg", "declination of the distortion-corrected position (header WCS)"),
    "mag": ("mag", "catalogue magnitude"),
    "dprime": ("pix", "observed rms radius d' (eq:d_obs)"),
    "subsample": ("", "'small' (1.0 < d' < 1.5 px), 'large' (d' > 1.5 px) or '' (not in the shear sample)"),
    "e1": ("", "corrected ellipticity (stage d,a,i), chip frame"),
    "e2": ("", "corrected ellipticity (stage d,a,i), chip frame"),
    "G": ("", "shear susceptibility of the galaxy's subsample (eq:epsilon_gamma)"),
    "gamma1": ("", "shear estimate e1/G in the sky frame (+ east-west)"),
    "gamma2": ("", "shear estimate e2/G in the sky frame (+ north-east/south-west)"),
    "gamma1_chip": ("", "shear estimate e1/G in the chip frame (x, y)"),
    "gamma2_chip": ("", "shear estimate e2/G in the chip frame (x, y)"),
    "gamma_err": ("", "1-sigma error of each shear component, shape noise included"),
    "weight": ("", "inverse variance 1/gamma_err^2; 0 outside the shear sample"),
    "flags": ("", "ksbcore.flags bits (0 = good)"),
}


def _chip_headers(dataset):
    """(field name, chip) -> merged header of the galaxy fields' images."""
    out = {}
    for spec in dataset.of_kind("galaxies"):
        with fits.open(spec.image, memmap=False) as hdul:
            for hdu in hdul[1:]:
                if "DETECTOR" in hdu.header:
                    out[(spec.name, int(hdu.header["DETECTOR"]))] = hdu.header.copy()
    return out


def _sky_matrix(w):
    """Linear map from chip pixels to (east, north) tangent-plane offsets at CRPIX, degrees."""
    cd = np.asarray(w.wcs.cd, float)
    # CD rows: (RA, Dec); east is +RA, so (east, north) = (cos(dec) dRA, dDec) ~ CD itself on the tangent plane
    return cd


def sky_positions(galaxies, headers, distortion="trauger"):
    """RA, Dec (deg) of each galaxy, and the pixel-to-sky matrix of its chip.

    Returns
    -------
    ra, dec : ndarray
        NaN where the chip has no WCS.
    matrix : ndarray, shape (N, 2, 2)
        CD matrix of the galaxy's chip (NaN without a WCS).
    """
    n = len(galaxies)
    ra, dec = np.full(n, np.nan), np.full(n, np.nan)
    matrix = np.full((n, 2, 2), np.nan)
    field = np.asarray(galaxies["field"]).astype(str)
    chip = np.asarray(galaxies["chip"], int)
    x, y = np.asarray(galaxies["x"], float), np.asarray(galaxies["y"], float)
    if "x_input" in galaxies.colnames:
        x = np.where(np.isfinite(x), x, np.asarray(galaxies["x_input"], float))
        y = np.where(np.isfinite(y), y, np.asarray(galaxies["y_input"], float))
    for (name, c), header in headers.items():
        rows = np.flatnonzero((field == name) & (chip == c))
        w = chip_wcs(header)
        if rows.size == 0 or w is None:
            continue
        xc, yc = x[rows], y[rows]
        if distortion != "none" and c in wfpc2.CHIPS:
            xc, yc = wfpc2.corrected_position(c, xc, yc, solution=distortion)
        ra[rows], dec[rows] = w.all_pix2world(np.asarray(xc, float), np.asarray(yc, float), 0)
        matrix[rows] = _sky_matrix(w)
    return ra, dec, matrix


def _to_sky(g1, g2, matrix):
    """Shear components from the chip frame to (east, north) through the
    orthogonal part of each pixel-to-sky matrix (a rotation, and a reflection
    when the image is mirrored: east to the left)."""
    out1, out2 = np.full(g1.shape, np.nan), np.full(g2.shape, np.nan)
    ok = np.all(np.isfinite(matrix.reshape(len(g1), -1)), axis=1)
    if not ok.any():
        return out1, out2
    u, _, vt = np.linalg.svd(matrix[ok])
    rot = u @ vt  # the orthogonal factor of the polar decomposition
    q = np.zeros((ok.sum(), 2, 2))
    q[:, 0, 0], q[:, 1, 1] = 1 + g1[ok], 1 - g1[ok]
    q[:, 0, 1] = q[:, 1, 0] = g2[ok]
    q = rot @ q @ np.transpose(rot, (0, 2, 1))
    out1[ok] = (q[:, 0, 0] - q[:, 1, 1]) / 2.0
    out2[ok] = q[:, 0, 1]
    return out1, out2


def shear_catalogue(galaxies, dataset, small_range=(1.0, 1.5), large_min=1.5, e_max=1.0, distortion="trauger",
                    noise_bias="none"):
    """The per-galaxy shear catalogue of a run (see the module docstring).

    Parameters
    ----------
    galaxies : Table
        The run's corrected catalogue (:meth:`ksbcore.pipeline.Pipeline.galaxies`:
        ``e1_dai, e2_dai, lam_final, mu1_final, mu2_final, small, large, flags``...).
    dataset : ksbcore.io.Dataset
        For the images' headers (WCS).
    e_max, distortion
        As the run's parameters.
    noise_bias : {"none", "second_order", "renoise", "renoise_selection"}
        ``"second_order"``: each galaxy's second-order noise bias of ``e1, e2``
        and of its term of G (columns ``e1_noise_bias, e2_noise_bias,
        G_noise_bias``, :mod:`ksbcore.noise_bias`) is subtracted, as
        :func:`ksbcore.shear.shear` does for the run's ``shear.ecsv``: the
        catalogue's ``e1, e2`` are then the corrected estimates and ``G`` the
        corrected mean; ``"renoise"`` likewise with the re-noising's columns;
        ``"renoise_selection"`` also adds the subsample's selection response
        to ``G`` (the mean of ``R_S1, R_S2``, which are in the metadata;
        :mod:`ksbcore.selection_response`).

    Returns
    -------
    Table
    """
    n = len(galaxies)
    e1, e2 = np.asarray(galaxies["e1_dai"], float), np.asarray(galaxies["e2_dai"], float)
    bias = {c: np.asarray(v, float) for c, v in bias_columns(galaxies, noise_bias).items()}
    flags = np.asarray(galaxies["flags"], np.int64)
    with np.errstate(invalid="ignore"):
        good = ((flags & F.BAD_MOMENTS) == 0) & (np.hypot(e1, e2) < e_max) & np.isfinite(e1) & np.isfinite(e2)
    subsample = np.full(n, "", dtype="<U5")
    subsample[good & np.asarray(galaxies["small"], bool)] = "small"
    subsample[good & np.asarray(galaxies["large"], bool)] = "large"
    G = np.full(n, np.nan)
    meta = {}
    raw_err2 = 0.5 * (np.asarray(galaxies["e1_err"], float) ** 2 + np.asarray(galaxies["e2_err"], float) ** 2) \
        if "e1_err" in galaxies.colnames else np.zeros(n)
    # measurement variance of each galaxy's corrected e: its pixel-noise error scaled by its subsample's
    # amplification by the corrections; the shape noise, a property of the galaxies' intrinsic shapes
    # (which the corrected e estimates at every size), from the best-measured subsample ("large")
    meas2 = np.full(n, np.nan)
    for name in ("small", "large"):
        rows = subsample == name
        if rows.sum() < 2:
            continue
        s = shear(Table({"e1": e1[rows], "e2": e2[rows], "lam": galaxies["lam_final"][rows],
                         "mu1": galaxies["mu1_final"][rows], "mu2": galaxies["mu2_final"][rows],
                         "flags": np.zeros(rows.sum(), np.int64), **{c: b[rows] for c, b in bias.items()}}),
                  noise_bias=noise_bias, **_response(galaxies, noise_bias, name, small_range, large_min, e_max))
        raw = np.hypot(np.asarray(galaxies["e1"], float)[rows], np.asarray(galaxies["e2"], float)[rows])
        amplification = np.sqrt(np.mean(e1[rows] ** 2 + e2[rows] ** 2) / max(np.mean(raw ** 2), 1e-12))
        meas2[rows] = raw_err2[rows] * amplification ** 2
        G[rows] = s["G"]
        if noise_bias == "renoise_selection":
            # one G per galaxy: the selection's response (per component, equal for an isotropic selection) averaged
            G[rows] += np.nanmean([s["R_S1"], s["R_S2"]])
            meta[f"R_S1_{name}"], meta[f"R_S2_{name}"] = s["R_S1"], s["R_S2"]
        meta[f"G_{name}"] = float(G[rows][0])
        meta[f"n_{name}"] = int(rows.sum())
    if bias:  # each galaxy's e with its noise bias taken off, as shear() takes it off the means
        e1, e2 = e1 - bias["e1_noise_bias"], e2 - bias["e2_noise_bias"]
    reference = subsample == "large" if np.sum(subsample == "large") >= 2 else subsample != ""
    shape_noise2 = 0.0
    if reference.sum() >= 2:
        shape_noise2 = max(0.5 * (np.var(e1[reference]) + np.var(e2[reference]))
                           - float(np.nanmean(meas2[reference])), 0.0)
    meta["sigma_sn"] = float(np.sqrt(shape_noise2))
    if bias:
        meta["noise_bias"] = noise_bias
    with np.errstate(invalid="ignore"):
        gamma_err = np.where(np.isfinite(G), np.sqrt(shape_noise2 + meas2) / np.abs(G), np.inf)
    g1_chip, g2_chip = e1 / G, e2 / G
    ra, dec, matrix = sky_positions(galaxies, _chip_headers(dataset), distortion)
    g1, g2 = _to_sky(np.nan_to_num(g1_chip), np.nan_to_num(g2_chip), matrix)
    usable = np.isfinite(G) & np.isfinite(gamma_err)
    weight = np.where(usable, 1.0 / np.where(usable, gamma_err, 1.0) ** 2, 0.0)
    table = Table()
    for name in ("pointing", "field", "id", "chip", "x", "y"):
        if name in galaxies.colnames:
            table[name] = galaxies[name]
    if np.isfinite(ra).any():
        table["ra"], table["dec"] = ra, dec
    for name in ("mag", "dprime"):
        if name in galaxies.colnames:
            table[name] = galaxies[name]
    table["subsample"] = subsample
    table["e1"], table["e2"], table["G"] = e1, e2, G
    if np.isfinite(ra).any():
        table["gamma1"], table["gamma2"] = np.where(usable, g1, np.nan), np.where(usable, g2, np.nan)
    table["gamma1_chip"], table["gamma2_chip"] = np.where(usable, g1_chip, np.nan), np.where(usable, g2_chip, np.nan)
    table["gamma_err"] = np.where(usable, gamma_err, np.nan)
    table["weight"] = weight
    table["flags"] = flags
    for name in table.colnames:
        unit, description = COLUMNS[name]
        table[name].description = description
        if unit:
            table[name].unit = unit
    table.meta.update({k.upper(): v for k, v in meta.items()})
    table.meta["COMMENT"] = ["per-galaxy shear estimates of ksbcore (RRG 2000); see ksbcore.archival.lensing",
                             "TreeCorr: ra_col=ra dec_col=dec ra_units=deg dec_units=deg g1_col=gamma1 "
                             "g2_col=gamma2 w_col=weight"]
    return table


def _response(galaxies, noise_bias, sample, small_range, large_min, e_max):
    """:func:`ksbcore.shear.shear`'s ``selection_response`` of one subsample over the whole
    catalogue, for ``"renoise_selection"`` (:mod:`ksbcore.selection_response`); else nothing."""
    if noise_bias != "renoise_selection":
        return {}
    response = sample_response(galaxies, np.unique(np.asarray(galaxies["chip"], int)), sample,
                               (small_range, large_min), e_max)
    return {"selection_response": [response["R_S1"], response["R_S2"]]}


def write_shear_catalogue(result_set, result, dataset, params):
    """Write ``shear_catalogue.fits`` into a run's result set
    (:class:`ksbcore.outputs.ResultSet`; called by ``run_to_directory``)."""
    table = shear_catalogue(result.galaxies, dataset, small_range=params.small_range, large_min=params.large_min,
                            e_max=params.e_max, distortion=params.distortion, noise_bias=in_effect(params))
    result_set.write_table(table, FILE_NAME)
    return table
