"""The HST WFPC2 instrument: geometry, chip layout and camera distortion.

Everything here is transcribed from the public files listed beside each
constant (copies in the project's reference notes, ``reference/wfpc2/``);
nothing is read from disk at run time.  Pixel conventions are those of
:mod:`ksbcore.conventions`: 0-based, ``(x, y)`` = (column, row), pixel centres
on integers, chip centre :data:`CHIP_CENTER`.  :data:`WFPC2` is the
:class:`ksbcore.instrument.Instrument` of the chain (registered as "WFPC2");
the numbers live in :mod:`ksbcore.wfpc2_geometry` and
:mod:`ksbcore.wfpc2_distortion`, and are all importable from here.

Chips
    1 = PC1 (Planetary Camera), 2, 3, 4 = WF2, WF3, WF4 (Wide Field cameras).
    Each is an 800 x 800 CCD of 15 um pixels.  The ``(0, 0)`` corner of each
    chip sits near the apex of the pyramid mirror, and the first ~50 rows and
    columns are vignetted by it.

Camera distortion
    Four published cubic solutions, selected by ``solution=``:

    ``"trauger"`` (default)
        The drizzle "trauger" coefficient files (Trauger et al. 1995), the
        only colour-dependent one: each coefficient is
        ``A + B (n - 1.5) + C (n - 1.5)^2`` with ``n`` the refractive index of
        MgF2 (the flat-fielder lens) at the effective wavelength, see
        :func:`mgf2_index`.  Files ``wf2-trauger.txt`` ... ``pc1-trauger.txt``.
    ``"cubic"``
        The WFPC2 Instrument Handbook cubic (Holtzman et al. 1995, the solution
        the paper uses), files ``wf2-cubic.txt`` ...; it maps each chip into
        the PC1 "metachip" frame (a rotation by a multiple of 90 deg and a
        scale of ~2.187), which is removed, see below.
    ``"anderson_king"``
        Anderson & King (2003, PASP 115, 113), F555W, as transcribed in
        IDLAstro ``wfpc2_metric.pro`` (file ``anderson_king_2003_F555W.txt``).
    ``"idctab"``
        The pipeline IDCTAB ``sad1946fu_idc.fits``, F814W rows (file
        ``idctab_sad1946fu_F814W_F606W_F555W.txt``).

    Every polynomial maps an *observed* (raw) chip position ``x'`` to a
    corrected ("true") position ``x``.  Its linear part at the chip centre is
    removed (see :func:`corrected_position`), so what is left is the shape
    distortion only, in chip pixels.  With ``x' = x + dx(x)`` (eq:deltax) the
    distortion matrix is ``phi = d(dx)/dx = I - dx/dx'`` to first order
    (eq:phi_def), see :func:`distortion_matrix`.

Layout for plots
    :func:`chip_to_mosaic` draws the chevron as the paper's fig:wf_shear does
    (WF2 upper left, WF3 lower left, WF4 lower right, PC1 upper right), with
    exact 90 deg steps and a small gap: a plotting convenience.
    :func:`chip_to_wf3_frame` is the physical placement (Anderson & King's
    global solution, in WF3 pixels).
"""

import numpy as np

from . import instrument
from .errors import DataError
from .wfpc2_distortion import (DEFAULT_SOLUTION, DEFAULT_WAVELENGTH_NM, SOLUTIONS, _as_xy, _check_chip, _per_chip,
                               corrected_position, distortion_ellipticity, distortion_matrix, distortion_polynomial,
                               linear_part, mgf2_index, observed_position, position_jacobian, radial_test)
from .wfpc2_geometry import (ANDERSON_KING_GLOBAL, CHIP_CENTER, CHIP_CORNER_RADIUS, CHIP_NAMES, CHIP_SIZE, CHIPS,
                             OFFTAB, PC_PLATE_SCALE_ARCSEC, PIXEL_SIZE_UM, PLATE_SCALE_ARCSEC, VIGNETTED_EDGE_PX,
                             WF_CHIPS, WF_PLATE_SCALE_ARCSEC)

__all__ = [
    "WFPC2", "CHIPS", "WF_CHIPS", "CHIP_NAMES", "CHIP_SIZE", "CHIP_CENTER", "CHIP_CORNER_RADIUS", "PIXEL_SIZE_UM",
    "PLATE_SCALE_ARCSEC", "WF_PLATE_SCALE_ARCSEC", "PC_PLATE_SCALE_ARCSEC",
    "VIGNETTED_EDGE_PX", "OFFTAB", "ANDERSON_KING_GLOBAL", "SOLUTIONS",
    "DEFAULT_SOLUTION", "DEFAULT_WAVELENGTH_NM",
    "mgf2_index", "distortion_polynomial", "linear_part",
    "corrected_position", "observed_position", "position_jacobian", "distortion_matrix",
    "distortion_ellipticity", "radial_test", "chip_grid", "vignetted",
    "chip_reference", "mosaic_offset", "mosaic_angle_deg", "chip_to_mosaic", "chip_to_wf3_frame",
]

# --------------------------------------------------------------------------
# Grids and edges
# --------------------------------------------------------------------------

def chip_grid(step=50, size=CHIP_SIZE):
    """A square grid of pixel positions covering a chip, symmetric about its
    centre (for whisker plots and chip averages).

    Parameters
    ----------
    step : int
        Grid spacing, pixels; ``step=1`` gives every pixel centre.
    size : int
        Chip side, pixels.

    Returns
    -------
    x, y : ndarray, shape (n*n,)
        0-based pixel positions, x varying fastest.  ``chip_grid(50)`` gives
        24.5, 74.5, ..., 774.5 along each axis.
    """
    if step <= 0:
        msg = f"step={step!r}: grid step must be a positive number of pixels"
        raise DataError(msg)
    n = int(size // step)
    start = (size - 1) / 2 - (n - 1) * step / 2
    axis = start + step * np.arange(n)
    yy, xx = np.meshgrid(axis, axis, indexing="ij")
    return xx.ravel(), yy.ravel()


def vignetted(x, y, edge=VIGNETTED_EDGE_PX):
    """True where ``(x, y)`` lies in the vignetted strip along the x = 0 or
    y = 0 edge (the pyramid shadow, nearest the apex), ``edge`` pixels wide."""
    x, y = _as_xy(x, y)
    return (x < edge - 0.5) | (y < edge - 0.5)


def chip_reference(chip, date=None):
    """OFFTAB orientation and V2/V3 position of a chip at an epoch.

    Parameters
    ----------
    chip : int
        1 to 4.
    date : str or None
        ISO date; the latest OFFTAB epoch on or before it is used (the first
        epoch for earlier dates).  Default: the first epoch, 1994-01-25.
        Only V2REF/V3REF change between epochs (by < 0.1 arcsec).

    Returns
    -------
    theta_deg, v2_arcsec, v3_arcsec : float
    """
    _check_chip(chip)
    rows = [r for r in OFFTAB if r[1] == int(chip)]
    before = [r for r in rows if date is not None and r[0] <= str(date)]
    row = before[-1] if before else rows[0]
    return row[2], row[3], row[4]


# --------------------------------------------------------------------------
# Layout
# --------------------------------------------------------------------------

# Plotting convenience (fig:wf_shear): rotation of each chip's axes in the
# plot, degrees counter-clockwise.  These are Anderson & King's global angles
# (WF3 0, WF4 90.551, PC1 180.178, WF2 269.682) plus 180 deg, rounded to exact
# quarter turns: the paper's figure is the WF3 frame turned by 180 deg.
_MOSAIC_ANGLE_DEG = {1: 0, 2: 90, 3: 180, 4: 270}
_MOSAIC_GAP_PX = 20.0  # WF pixels between a chip's (0, 0) pixel and the apex, each axis
#: (chip, x, y) of the PSF of the paper's validity simulation (section "validity"): WF2, pixel (100, 100).
VALIDITY_POSITION = (2, 100.0, 100.0)


def mosaic_offset(chip):
    """Plot position of a chip's ``(0, 0)`` pixel in :func:`chip_to_mosaic`
    coordinates (WF pixels, apex at the origin)."""
    x, y = chip_to_mosaic(chip, 0.0, 0.0)
    return float(x[0]), float(y[0])


def chip_to_mosaic(chip, x, y, gap=_MOSAIC_GAP_PX):
    """Chip pixels to the chevron plot frame of fig:wf_shear.

    WF2 upper left, WF3 lower left, WF4 lower right, PC1 upper right; each
    chip turned by 90 deg from its neighbour (WF2 90, WF3 180, WF4 270, PC1 0
    deg counter-clockwise), its ``(0, 0)`` corner at ``(gap, gap)`` chip pixels
    from the apex at the plot origin, PC1 shrunk by its plate scale.

    What is physical: the chip order, which corner is at the apex, the sense
    of the quarter turns (no reflections, so a vector or ellipticity keeps its
    handedness) and the PC/WF size ratio.  What is a plotting convenience: the
    exact 90 deg steps (really 90.55, 89.63, 89.82 deg), the gap, and the
    overall orientation (the WF3 frame turned by 180 deg, as the paper draws
    it).  For the true placement use :func:`chip_to_wf3_frame`.

    Parameters
    ----------
    chip : int or array_like of int
        1 to 4.
    x, y : array_like
        0-based chip pixels.
    gap : float
        Chip pixels between the apex and the ``(0, 0)`` pixel along each axis.

    Returns
    -------
    X, Y : ndarray
        Plot coordinates, WF pixels (~0.1 arcsec).

    Notes
    -----
    A chip-frame ellipticity ``(e1, e2)`` is drawn in this frame after a
    rotation by twice the chip angle (spin 2): ``R(2 theta) e``.
    """
    x, y = _as_xy(x, y)

    def place(c, xx, yy):
        t = np.deg2rad(_MOSAIC_ANGLE_DEG[c])
        s = PLATE_SCALE_ARCSEC[c] / PLATE_SCALE_ARCSEC[3]
        u, v = (xx + gap) * s, (yy + gap) * s
        return np.stack([u * np.cos(t) - v * np.sin(t), u * np.sin(t) + v * np.cos(t)], -1)

    out = _per_chip(chip, x, y, place, (2,))
    return out[..., 0], out[..., 1]


def mosaic_angle_deg(chip):
    """Rotation of a chip's axes in the :func:`chip_to_mosaic` frame, degrees
    counter-clockwise (rotate chip-frame e by twice this to draw it)."""
    _check_chip(chip)
    return float(_MOSAIC_ANGLE_DEG[int(chip)])


def chip_to_wf3_frame(chip, x, y, epoch=1994, filter_name="F814W"):
    """Physical placement of chip pixels in the WF3 pixel frame (Anderson & King 2003).

    Applies the Anderson & King distortion correction of the chip
    (``xout = x + sum A_k f_k``, *with* its linear terms, as published), then
    their global solution ``X = a (xn cos t - yn sin t) + x0``,
    ``Y = a (xn sin t + yn cos t) + y0``, ``xn = xout - 425``,
    ``a = alphaf * alphak`` (:data:`ANDERSON_KING_GLOBAL`).

    Parameters
    ----------
    chip : int or array_like of int
        1 to 4.
    x, y : array_like
        0-based raw chip pixels.
    epoch : {1994, 1998, 2002}
        Epoch of the chip offsets ``x0, y0``.
    filter_name : str
        Filter for the scale ``alphaf``.

    Returns
    -------
    X, Y : ndarray
        WF3-frame pixels (WF3 pixel 425, 425 is fixed).
    """
    glob = ANDERSON_KING_GLOBAL
    if epoch not in glob["x0"]:
        msg = f"epoch={epoch!r}: Anderson & King chip offsets exist for {tuple(glob['x0'])}"
        raise DataError(msg)
    if filter_name not in glob["alphaf"]:
        msg = f"filter_name={filter_name!r}: Anderson & King scales exist for {tuple(glob['alphaf'])}"
        raise DataError(msg)
    x, y = _as_xy(x, y)

    def place(c, xx, yy):
        out = distortion_polynomial(c, "anderson_king").value(xx, yy) - 425.0
        a = glob["alphaf"][filter_name] * glob["alphak"][c]
        t = np.deg2rad(glob["theta_deg"][c])
        X = a * (out[..., 0] * np.cos(t) - out[..., 1] * np.sin(t)) + glob["x0"][epoch][c]
        Y = a * (out[..., 0] * np.sin(t) + out[..., 1] * np.cos(t)) + glob["y0"][epoch][c]
        return np.stack([X, Y], -1)

    res = _per_chip(chip, x, y, place, (2,))
    return res[..., 0], res[..., 1]


# --------------------------------------------------------------------------
# The instrument
# --------------------------------------------------------------------------

class _WFPC2(instrument.Instrument):
    """HST WFPC2 as a :class:`ksbcore.instrument.Instrument`: chips 1-4 of
    800 x 800 pixels, the WF chips 2, 3, 4 as science chips, the four
    published distortion solutions (default "trauger"), the chevron layout."""

    name = "WFPC2"
    chips = CHIPS
    science_chips = WF_CHIPS
    distortion_solutions = SOLUTIONS
    default_distortion = DEFAULT_SOLUTION

    def chip_shape(self, chip):
        _check_chip(chip)
        return CHIP_SIZE, CHIP_SIZE

    def chip_name(self, chip):
        return CHIP_NAMES.get(int(chip), str(chip))

    def pixel_scale_arcsec(self, chip):
        _check_chip(chip)
        return PLATE_SCALE_ARCSEC[int(chip)]

    def distortion_matrix(self, chip, x, y, solution):
        self.check_distortion(solution)
        return distortion_matrix(chip, x, y, solution=solution)

    def chip_to_mosaic(self, chip, x, y):
        return chip_to_mosaic(chip, x, y)

    def mosaic_angle_deg(self, chip):
        return mosaic_angle_deg(chip)

    mosaic_unit = "WF px"
    mosaic_note = ("Chips WF2, WF3, WF4 are upper left, lower left and lower right (PC1, not shown, would be "
                   "upper right).")

    def reference_position(self):
        # the paper's validity simulation puts its Tiny Tim PSF at WF2 pixel (100, 100)
        return VALIDITY_POSITION


#: The WFPC2 instrument (registered as "WFPC2").
WFPC2 = instrument.register(_WFPC2())
