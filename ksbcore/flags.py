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
DECONVOLUTION_UNRESOLVED = 1 << 11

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
    "DECONVOLUTION_UNRESOLVED": (DECONVOLUTION_UNRESOLVED, "exact PSF correction not exact here: weight out of "
                                 "the pixel band or stamp narrower than 15 omega_t (ksbcore.exact)"),
}

#: Bits that make a moment measurement unusable.
BAD_MOMENTS = (EDGE | MASKED | NONFINITE | CENTROID_NOT_CONVERGED | CENTROID_SHIFT
               | NONPOSITIVE_FLUX | NOT_POSITIVE_DEFINITE | OFF_IMAGE | DECONVOLUTION_UNRESOLVED)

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
