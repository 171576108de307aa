"""WFPC2 geometry: chips, sizes, plate scales, orientations (part of :mod:`ksbcore.wfpc2`).

Transcribed from the public files listed beside each constant (copies in the
project's reference notes, ``reference/wfpc2/``); import them from
:mod:`ksbcore.wfpc2`.  Pixels: :mod:`ksbcore.conventions`.
"""

import numpy as np

# --------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------

#: All chips, and the Wide Field ones.
CHIPS = (1, 2, 3, 4)
WF_CHIPS = (2, 3, 4)
CHIP_NAMES = {1: "PC1", 2: "WF2", 3: "WF3", 4: "WF4"}

CHIP_SIZE = 800  # pixels per side, every chip
#: Centre of a chip in 0-based pixels, (x, y): the centre of the rotated ellipticities.
CHIP_CENTER = ((CHIP_SIZE - 1) / 2, (CHIP_SIZE - 1) / 2)
#: Distance from the centre to a corner of a chip, pixels.
CHIP_CORNER_RADIUS = float(np.hypot(CHIP_SIZE / 2, CHIP_SIZE / 2))
PIXEL_SIZE_UM = 15.0  # micron per pixel

#: Plate scale per chip, arcsec per pixel: IDCTAB sad1946fu F814W ``SCALE``.
PLATE_SCALE_ARCSEC = {1: 0.045549, 2: 0.099626, 3: 0.099606, 4: 0.099654}
WF_PLATE_SCALE_ARCSEC = 0.0996  # arcsec per pixel, nominal WF (reference README)
PC_PLATE_SCALE_ARCSEC = 0.0455  # arcsec per pixel, nominal PC

#: Width of the vignetted (pyramid-shadow) strip along the x = 0 and y = 0
#: edges, pixels.  The shadow is 45-50 px wide; Anderson & King (2003) use
#: pixels 50..800 only.
VIGNETTED_EDGE_PX = 50

#: OFFTAB ``s9518396u_off.fits`` (stwcs test data): per epoch and chip,
#: ``(date, chip, THETA deg, V2REF arcsec, V3REF arcsec)``.  THETA is the angle
#: of the chip's +y axis from V3; it does not change with epoch.
OFFTAB = (
    ("1994-01-25", 1, 224.848, 2.5363, -30.4887), ("1994-01-25", 2, 314.352, -52.2587, -5.0489),
    ("1994-01-25", 3, 44.67, 0.87, 47.96), ("1994-01-25", 4, 135.221, 55.4618, -6.1592),
    ("1994-06-16", 1, 224.848, 2.5178, -30.4564), ("1994-06-16", 2, 314.352, -52.2627, -5.094),
    ("1994-06-16", 3, 44.67, 0.87, 47.96), ("1994-06-16", 4, 135.221, 55.4796, -6.2007),
    ("1995-09-23", 1, 224.848, 2.5511, -30.3788), ("1995-09-23", 2, 314.352, -52.241, -5.0692),
    ("1995-09-23", 3, 44.67, 0.87, 47.96), ("1995-09-23", 4, 135.221, 55.4611, -6.1557),
    ("1997-11-02", 1, 224.848, 2.5752, -30.2821), ("1997-11-02", 2, 314.352, -52.2138, -5.0218),
    ("1997-11-02", 3, 44.67, 0.87, 47.96), ("1997-11-02", 4, 135.221, 55.4375, -6.0974),
    ("1999-07-08", 1, 224.848, 2.5842, -30.2433), ("1999-07-08", 2, 314.352, -52.2034, -4.9999),
    ("1999-07-08", 3, 44.67, 0.87, 47.96), ("1999-07-08", 4, 135.221, 55.4289, -6.0763),
    ("2000-08-09", 1, 224.848, 2.5868, -30.2053), ("2000-08-09", 2, 314.352, -52.1922, -4.9745),
    ("2000-08-09", 3, 44.67, 0.87, 47.96), ("2000-08-09", 4, 135.221, 55.4161, -6.0524),
    ("2004-03-23", 1, 224.848, 2.5922, -30.1615), ("2004-03-23", 2, 314.352, -52.179, -4.9498),
    ("2004-03-23", 3, 44.67, 0.87, 47.96), ("2004-03-23", 4, 135.221, 55.4068, -6.0278),
    ("2006-02-27", 1, 224.848, 2.6028, -30.1692), ("2006-02-27", 2, 314.352, -52.1761, -4.9681),
    ("2006-02-27", 3, 44.67, 0.87, 47.96), ("2006-02-27", 4, 135.221, 55.4245, -6.0467),
    ("2007-08-17", 1, 224.848, 2.5697, -30.1758), ("2007-08-17", 2, 314.352, -52.2021, -4.9746),
    ("2007-08-17", 3, 44.67, 0.87, 47.96), ("2007-08-17", 4, 135.221, 55.4275, -6.0805),
)

#: Anderson & King (2003) global placement of each chip in the WF3 frame
#: (``anderson_king_2003_F555W.txt``, from IDLAstro ``wfpc2_metric.pro``):
#: ``X = a (xn cos t - yn sin t) + x0``, ``Y = a (xn sin t + yn cos t) + y0``
#: with ``xn = xout - 425`` (0-based, distortion-corrected), ``a = alphaf *
#: alphak``.  ``x0, y0`` per epoch, WF3 pixels.
ANDERSON_KING_GLOBAL = {
    "alphak": {1: 0.45729, 2: 1.00020, 3: 1.0000, 4: 1.00048},
    "theta_deg": {1: 180.178, 2: 269.682, 3: 0.0, 4: 90.551},
    "x0": {1994: {1: -140.2, 2: 430.1, 3: 425.0, 4: -347.2},
           1998: {1: -139.4, 2: 430.0, 3: 425.0, 4: -346.1},
           2002: {1: -138.8, 2: 430.3, 3: 425.0, 4: -345.5}},
    "y0": {1994: {1: -123.3, 2: -328.4, 3: 425.0, 4: 423.9},
           1998: {1: -121.5, 2: -327.9, 3: 425.0, 4: 424.2},
           2002: {1: -120.8, 2: -327.2, 3: 425.0, 4: 424.4}},
    "alphaf": {"F300W": 0.99953, "F336W": 0.99953, "F439W": 0.99978,
               "F555W": 1.0, "F814W": 1.00036},
}
