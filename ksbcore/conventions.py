"""Conventions of ksbcore, stated once.  Every other docstring points here.

Pixels
    0-based, in pixel order ``(x, y)``, **not** numpy axis order:
    ``x`` is the column (numpy axis 1), ``y`` the row (axis 0), and pixel
    centres sit on integers (as numpy, astropy and photutils).  ``image[y, x]``
    is the pixel at ``(x, y)``.  Readers of 1-based catalogues (SExtractor,
    IRAF, FOCAS) convert only when asked, with ``one_based=True``.

Moments
    Weighted moments use the normalised circular Gaussian weight of width
    ``omega`` (pixels), eq:w_Gaussian, about the centroid of eq:centroid.
    ``J_ij = I_ij / I`` and ``J_ijkl = I_ijkl / I`` (eq:iij_def, eq:jij_def).
    Tables carry the independent components ``j11, j12, j22`` and
    ``j1111, j1112, j1122, j1222, j2222`` (pixels^2 and pixels^4);
    index 1 is x, index 2 is y.

Ellipticity (a *distortion*, not a shear)
    ``e = (J11 - J22, 2 J12) / (J11 + J22)`` (eq:epsilon_def), ``|e| <= 1``
    for a positive-definite tensor.  Columns ``e1, e2`` always mean this.
    An ellipse of radii ``a >= b`` has ``|e| = (a^2 - b^2) / (a^2 + b^2)``
    (:func:`ksbcore.shapes.axis_ratio`).
    ``d2 = (J11 + J22) / 2`` (eq:d_def), pixels^2.

Shear
    ``gamma = <e> / G`` (eq:gamma_epsilon).  For round unweighted sources
    ``G = 2``, so ``e ~ 2 gamma``.  Columns ``gamma1, gamma2`` always mean shear,
    never ellipticity.

Rotation
    ``R(phi) = [[cos, -sin], [sin, cos]]`` (eq:r_matrix).  A frame rotated
    counter-clockwise by ``phi`` sees ``J' = R(-phi) J R(-phi)^T``; an
    ``l``-spinor transforms as ``v' = R(-l phi) v``.  Rotating the *image*
    counter-clockwise by ``phi`` instead rotates e and mu by ``+2 phi`` and nu
    by ``+4 phi``.

Rotated ellipticity (section "Application to HST images")
    ``e1r = e1 cos 2p + e2 sin 2p``, ``e2r = -e1 sin 2p + e2 cos 2p``, with
    ``p`` the polar angle of the object about the chip centre, counter-clockwise
    from +x.  ``e1r > 0`` radial, ``< 0`` tangential; ``e2r > 0`` an
    anti-clockwise swirl; the inverse is ``e = R(2 p) e^r``
    (:func:`ksbcore.shapes.ellipticity_from_rotated`).  The centre is that of the object's chip
    (:meth:`ksbcore.instrument.Instrument.chip_center`, ``((nx - 1) / 2, (ny -
    1) / 2)``); functions that take one default to :data:`CHIP_CENTER`, the
    WFPC2 chip's ``(399.5, 399.5)``.

Distortion
    ``x' = x + dx(x)``, observed ``x'``, true ``x``;
    ``phi_ij = d(dx_i)/dx_j`` (eq:phi_def)
    ``= [[kappa + g1, g2 + rho], [g2 - rho, kappa - g1]]``.  The WFPC2 camera
    polynomials map observed (raw) chip pixels to corrected positions, i.e. they
    give ``x(x')``, so ``phi = I - dx/dx'`` to first order.

Spinors
    ``lambda, mu, nu`` (section "rotations") are normalised by
    ``2 d^2 omega^2`` with the omega of the moments they come from; after the
    isotropic PSF correction that omega is ``omega_g`` (eq:omega_g).
"""

#: Default chip centre in 0-based pixels, (x, y): the WFPC2 chip's (the instrument's number).
from .wfpc2_geometry import CHIP_CENTER  # noqa: E402  (this module is documentation first)
