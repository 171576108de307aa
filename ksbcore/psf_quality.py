"""Quality of a fitted PSF-field model: residuals of the fitted and of held-out
stars, and their RMS against the fit order.

Residuals are star minus model ellipticity ``de1, de2`` at the stars used in
the fit (:meth:`ksbcore.psfmodel.PSFField.residuals`) and k-fold held out
(:meth:`~ksbcore.psfmodel.PSFField.cross_validate`).  The RMS of ``|de|`` of
``n`` values has the standard error ``rms / sqrt(2 n)`` (for normally
distributed residuals).
"""

import numpy as np
from astropy.table import Table

from .errors import KsbcoreError

__all__ = ["residual_tables", "rms", "order_scan"]


def residual_tables(fitted_psf, k=5, rng=0):
    """Residuals (star - model) of the fitted stars and their k-fold held-out residuals.

    Parameters
    ----------
    fitted_psf : ksbcore.psfmodel.PSFField
    k : int
        Folds of the cross-validation.
    rng : int or numpy.random.Generator
        Seed of the fold assignment.

    Returns
    -------
    fit, heldout : Table
        The rows of the stars used in the fit (``mag`` among the columns when
        the star table has it); ``heldout`` is empty when the stars are too
        few for ``k`` folds at this order.
    """
    fit = fitted_psf.residuals()
    try:
        held = fitted_psf.cross_validate(k, rng)
    except (KsbcoreError, ValueError, np.linalg.LinAlgError):  # too few stars for k folds at this order
        held = fit[:0].copy()
        held["fold"] = np.zeros(0, int)
    out = []
    for table in (fit, held):
        used = np.asarray(table["used"], bool) if len(table) else np.zeros(0, bool)
        out.append(table[used])
    return tuple(out)


def rms(de1, de2):
    """RMS of the residual modulus ``|de|`` over finite values, and its standard
    error ``rms / sqrt(2 n)``; NaN, NaN for none."""
    r = np.hypot(np.asarray(de1, float), np.asarray(de2, float))
    r = r[np.isfinite(r)]
    if not r.size:
        return np.nan, np.nan
    value = float(np.sqrt(np.mean(r**2)))
    return value, value / np.sqrt(2 * r.size)


def order_scan(fit_at_order, orders):
    """RMS residual ``|e|`` of the fitted and of held-out stars against fit order.

    Parameters
    ----------
    fit_at_order : callable
        ``fit_at_order(order) -> PSFField`` (e.g. the pipeline's cached fit).
    orders : iterable of int

    Returns
    -------
    Table
        ``order, rms_fit, rms_heldout, rms_heldout_err`` (dimensionless);
        NaN for an order that cannot be fitted.
    """
    rows = []
    for order in orders:
        try:
            fit, held = residual_tables(fit_at_order(order))
        except (KsbcoreError, ValueError, np.linalg.LinAlgError):  # e.g. more terms than stars on a chip
            rows.append((order, np.nan, np.nan, np.nan))
            continue
        rows.append((order, rms(fit["de1"], fit["de2"])[0], *rms(held["de1"], held["de2"])))
    return Table(rows=rows or None, names=("order", "rms_fit", "rms_heldout", "rms_heldout_err"),
                 dtype=(int, float, float, float))
