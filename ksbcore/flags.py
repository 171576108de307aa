"""The one registry of per-object flag bits.

Every table ksbcore returns has an integer column ``flags``; 0 means good.
A flagged object keeps its row (input order is preserved) and holds NaN in
every column that could not be computed.  Bits accumulate along the chain:
a galaxy whose PSF could not be evaluated carries ``PSF_INVALID`` on top of
whatever its moments had.

>>> describe(EDGE | NONPOSITIVE_FLUX)
['EDGE', 'NONPOSITIVE_FLUX']
"""

# Append only: values are written to files.
EDGE = 1 << 0
MASKED = 1 << 1
NONFINITE = 1 << 2
CENTROID_NOT_CONVERGED = 1 << 3
CENTROID_SHIFT = 1 << 4
NONPOSITIVE_FLUX = 1 << 5
NOT_POSITIVE_DEFINITE = 1 << 6
OFF_IMAGE = 1 << 7
PSF_INVALID = 1 << 8
CORRECTION_FAILED = 1 << 9
STAR_REJECTED = 1 << 10
WEIGHT_TOO_LARGE = 1 << 11
DECONVOLUTION_UNRESOLVED = 1 << 12
MOMENT_BREAKDOWN = 1 << 13
# Reasons ``ksbcore prepare`` gives for masking or rejecting a detection
# (ksbcore.archival); high bits, so the chain's own list can grow below them.
DQ_BAD_PIXEL = 1 << 20
NO_CR_REJECTION = 1 << 21
SATURATED = 1 << 22
NEAR_SATURATED_STAR = 1 << 23
BLEED_COLUMN = 1 << 24
DIFFRACTION_SPIKE = 1 << 25
CHIP_EDGE = 1 << 26
VIGNETTED = 1 << 27
CLASSIFIED_STAR = 1 << 28
ARTEFACT = 1 << 29
NO_DQ_FILE = 1 << 30
FAINT = 1 << 31
COSMIC_RAY = 1 << 32

FLAG_BITS = {
    "EDGE": (EDGE, "stamp runs off or across the image edge"),
    "MASKED": (MASKED, "masked pixel inside the stamp"),
    "NONFINITE": (NONFINITE, "non-finite (NaN or inf) pixel or variance inside the stamp"),
    "CENTROID_NOT_CONVERGED": (CENTROID_NOT_CONVERGED, "iterative centroid (eq:centroid) did not converge"),
    "CENTROID_SHIFT": (CENTROID_SHIFT, "centroid moved further than omega from the input position"),
    "NONPOSITIVE_FLUX": (NONPOSITIVE_FLUX, "weighted flux I (eq:iij_def) is not positive"),
    "NOT_POSITIVE_DEFINITE": (NOT_POSITIVE_DEFINITE, "quadrupole tensor is not positive definite"),
    "OFF_IMAGE": (OFF_IMAGE, "input position is not finite or lies off the image"),
    "PSF_INVALID": (PSF_INVALID, "PSF moments could not be computed or evaluated here"),
    "CORRECTION_FAILED": (CORRECTION_FAILED, "a correction stage gave a non-positive-definite tensor or non-finite value"),
    "STAR_REJECTED": (STAR_REJECTED, "star rejected by the selection (saturated, faint, close pair, clipped)"),
    "WEIGHT_TOO_LARGE": (WEIGHT_TOO_LARGE, "the weight's stamp (2 ceil(5 omega) + 1 px) is larger than the image: "
                         "not measured"),
    "DECONVOLUTION_UNRESOLVED": (DECONVOLUTION_UNRESOLVED, "exact PSF correction not exact here: weight out of "
                                 "the pixel band or stamp narrower than 15 omega_t (ksbcore.exact)"),
    "MOMENT_BREAKDOWN": (MOMENT_BREAKDOWN, "too small against its PSF for the moment corrections: the isotropic "
                         "correction amplifies the anisotropic one's residual beyond |Delta e| = 0.01 "
                         "(ksbcore.resolution)"),
    "DQ_BAD_PIXEL": (DQ_BAD_PIXEL, "a pixel near the object is bad in the data-quality file or in every exposure"),
    "NO_CR_REJECTION": (NO_CR_REJECTION, "a single exposure: cosmic rays could not be rejected"),
    "SATURATED": (SATURATED, "the object has saturated pixels"),
    "NEAR_SATURATED_STAR": (NEAR_SATURATED_STAR, "inside the halo of a saturated star"),
    "BLEED_COLUMN": (BLEED_COLUMN, "on or next to a saturated star's bleed column"),
    "DIFFRACTION_SPIKE": (DIFFRACTION_SPIKE, "on a saturated star's diffraction spike"),
    "CHIP_EDGE": (CHIP_EDGE, "its measurement stamp crosses the chip edge"),
    "VIGNETTED": (VIGNETTED, "in the pyramid's vignetted strip along the x = 0 or y = 0 edge"),
    "CLASSIFIED_STAR": (CLASSIFIED_STAR, "on the stellar locus of size against magnitude: a star, not a galaxy"),
    "ARTEFACT": (ARTEFACT, "smaller than the stellar locus: a hot pixel or cosmic-ray residual"),
    "NO_DQ_FILE": (NO_DQ_FILE, "no data-quality file: bad pixels are unknown"),
    "COSMIC_RAY": (COSMIC_RAY, "cosmic rays in two exposures at its centre: likely a residual, not a source"),
    "FAINT": (FAINT, "fainter than the catalogue's magnitude limit (the paper's I < 26)"),
}

#: Bits that make a moment measurement unusable.
BAD_MOMENTS = (EDGE | MASKED | NONFINITE | CENTROID_NOT_CONVERGED | CENTROID_SHIFT
               | NONPOSITIVE_FLUX | NOT_POSITIVE_DEFINITE | OFF_IMAGE | WEIGHT_TOO_LARGE
               | DECONVOLUTION_UNRESOLVED)

__all__ = ["FLAG_BITS", "BAD_MOMENTS", "describe", "explain", *FLAG_BITS]


def describe(value):
    """Names of the bits set in one flag value, in bit order."""
    value = int(value)
    return [name for name, (bit, _) in FLAG_BITS.items() if value & bit]


def explain(value):
    """One line of words for a flag value (``'good'`` for 0)."""
    names = describe(value)
    if not names:
        return "good"
    return "; ".join(f"{name}: {FLAG_BITS[name][1]}" for name in names)
