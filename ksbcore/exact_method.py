"""The ``exact`` correction method: galaxies deconvolved by a pixel-level PSF model.

Two pieces, plugged into the seams of :mod:`ksbcore.strategies` and
:mod:`ksbcore.psfmodel` (nothing else in the chain tests the method's name):

:class:`PixelField` (PSF-field model ``"pixel"``)
    One :class:`ksbcore.epsf.PixelPSFField` per chip and star field
    (:class:`ksbcore.pixelfield.PixelPSFModel`), fitted to the selected stars'
    pixels after each chip's sky, with the pipeline's noise estimate as the
    variance and, where the star field's manifest gives ``gain_e_per_dn``, the
    stars' own photon noise (the pixel fit's ``gain``: without it a bright
    star's weight is too high and the clipping rejects the brightest stars
    for their photon noise).  On the sample data (gain 7 e-/DN in its
    manifest) ``ksbcore run --method exact`` recovers m = -0.08 +- 0.20,
    c = (-0.005, +0.003) +- 0.006 on 18 chips (chi^2 46 for 36 dof) with the
    gain; without it chip 4's model was unusable (584 of its 671 galaxies
    flagged ``PSF_INVALID``, 12 unflagged against 520) and the run gave
    m = -0.83 +- 0.37 on 15 chips (chi^2 174 for 30 dof).  The star fields a data set combines (e.g. M4 and NGC 6572) are
    fitted apart and their term images averaged, weighted by the stars used,
    as the moment model combines their moments.  The polynomial order of the
    pixel values is :data:`PIXEL_ORDER` (0: one effective PSF per chip), the
    order cross-validation picks on the sample data: the moment model's
    ``fit_order`` (5 by default) is far beyond what a few hundred stars carry
    at ``N^2 = 16`` unknowns per frequency and term.  On the 157 selected M4
    stars of chip 3, :func:`ksbcore.pixelfield.select_pixel_order` with 5
    folds (background variance plus the stars' photon noise, ``gain`` 7)
    gives a mean held-out chi^2 of 18.9 +- 8.1 for order 0 (122 stars used;
    the mean is the bright stars' model error) and no score for order 1 (its
    PSF field degenerates at some stars: they do not carry 48 unknowns per
    frequency).  The earlier 43 +- 10 (order 0) and 956 +- 324 (order 1) were
    measured on all 335 catalogue stars (the saturated and crowded ones the
    selection rejects included) with a fit whose rejection rounds used up its
    position steps (the stars never left their starting centroids); fixed,
    the same 335 give 15.9 +- 1.9 and 749 +- 310: the crowded and saturated
    stars do not carry order 1 either (the held-out evaluation is not the
    cause: the order-1 fit follows those stars' outliers).  On a
    simulated chip of 169 such stars order 1 wins for a PSF varying linearly
    (held-out chi^2 1.24 +- 0.06 against 14.3 +- 3.6) and order 0 for a
    constant one (0.98 +- 0.02 against 4.5 +- 2.0).  The scan costs tens of s
    of CPU per chip and star field: too slow to run in every ``ksbcore run``.
    :meth:`PixelField.evaluate` measures the model's PSF images as a star at
    that position would be measured (shifted to its sub-pixel offset, every
    ``N``-th sample, weight ``omega_star``: at the pixel centre they were
    offset from the M4 stars by <de2> = +0.042 +- 0.006 and 7.7% in size,
    the rho2/rho5 signal; at the stars' offsets by -0.002 +- 0.004,
    +0.003 +- 0.006 and -2.3% +- 0.5%), inverts them with the improved chain
    (:func:`ksbcore.psf.psf_moments`) and removes the camera distortion as
    for the stars (:func:`ksbcore.psf.correct_psf_distortion`): a
    ``psf_moments`` table, so the star residuals, whiskers, PSF grid and the
    stars' self-correction work as for the moment model.

:class:`ExactStrategy` (``method="exact"``)
    Measures each galaxy with :func:`ksbcore.measure_deconvolved` through the
    chip's pixel PSF after the sky, variance the chip's noise estimate
    (:func:`ksbcore.measure.sky_and_noise`): intrinsic moments at
    ``omega_t = sqrt(omega^2 + g^2)``, flags ``DECONVOLUTION_UNRESOLVED``
    where the kernel is out of band or the stamp too narrow, ``PSF_INVALID``
    (NaN moments) on a chip without a PSF model.

What the stage columns hold for this method
    * ``e1, e2`` (raw) and ``dprime``: the deconvolved (intrinsic) moments at
      ``omega_t`` -- PSF-free already, so ``d'`` is the intrinsic size;
    * ``_d``: those after the camera correction (:func:`ksbcore.correct`,
      stage ``d``);
    * ``_da`` and ``_dai``: the same as ``_d`` (stages ``a`` and ``i`` have
      nothing left to remove), so tab:stats' "d,a" and "d,a,i" rows and the
      dashboard's final stage are the method's final shapes;
    * the stars (measured, not deconvolved: they are the PSF) are
      self-corrected through the improved chain with the pixel model's PSF
      moments, stages d, a: their residual ellipticity tests the pixel
      model as it tests the moment model.
"""

import numpy as np
from astropy.table import Table

from . import flags as fl
from .correct import correct_stages
from . import instrument as instruments
from .errors import DataError, FitError
from .exact import measure_deconvolved
from .measure import _image_arrays, measure_field, sky_and_noise
from .moments import measure_moments
from .noise_bias import NOISE_BIAS_COLUMNS
from .renoise import RENOISE_SEED
from .pixelfield import PixelPSFModel
from .psf import PSF_COLUMNS, correct_psf_distortion, psf_moments
from .psfmodel import PSFField, register
from .strategies import CorrectionStrategy, register as register_strategy
from .vocabulary import Method, Stage
from .wfpc2 import WFPC2

__all__ = ["PixelField", "ExactStrategy", "PIXEL_ORDER"]

#: Polynomial order in chip position of the pixel values (module docstring: why 0).
PIXEL_ORDER = 0
_CHUNK = 256  # PSF images evaluated at a time (each (N S)^2 floats)


def _field_image(images, chip):
    """A chip's image after its sky, and its noise variance (:func:`sky_and_noise`)."""
    image = _image_arrays({chip: images[chip]})[chip]
    sky, sigma = sky_and_noise(image)
    return image - sky, sky, sigma


def _star_moments(images, oversampling, omega_star, phase=None):
    """``measure_moments`` of effective-PSF images ``(n, N S, N S)`` as stars at sub-pixel
    offsets ``phase`` (n, 2) from a pixel centre (default 0): such a star samples the effective
    PSF shifted by its offset every ``N``-th sample from the centre, times ``N^2`` (the
    convention of :func:`ksbcore.build_psf_image`).

    The offset matters: at WF sampling a star's weighted moments depend on where it falls in
    its pixel (by ~8% in size and ~0.04 in e for the M4 stars of chip 3 against their model
    measured at the pixel centre), so the model is compared with a star at the star's own
    offset."""
    N = int(oversampling)
    n = images.shape[0]
    phase = np.zeros((n, 2)) if phase is None else np.asarray(phase, float)
    if np.any(phase != 0):
        # P(u - delta): an exact shift of the band-limited samples
        M = images.shape[-1]
        nu = np.fft.fftfreq(M, d=1.0 / N)
        spectra = np.fft.fft2(np.fft.ifftshift(images, axes=(-2, -1)))
        spectra *= np.exp(-2j * np.pi * (nu[None, None, :] * phase[:, 0, None, None]
                                         + nu[None, :, None] * phase[:, 1, None, None]))
        images = np.fft.fftshift(np.fft.ifft2(spectra).real, axes=(-2, -1))
    pixels = images[:, ::N, ::N] * N**2
    S = pixels.shape[-1]
    mosaic = pixels.transpose(1, 0, 2).reshape(S, n * S)
    return measure_moments(mosaic, S // 2 + S * np.arange(n) + phase[:, 0], S // 2 + phase[:, 1], omega_star)


@register
class PixelField(PSFField):
    """Pixel-level PSF model of the pipeline (module docstring): the ``"pixel"`` PSF field.

    Attributes
    ----------
    model : ksbcore.pixelfield.PixelPSFModel
        One field per chip (the star fields' average).
    omega_star : float
        Weight width (pixels) the PSF moments are measured with (the stars').
    distortion : str
        The camera solution removed from the PSF moments (``"none"``: none).
    notes : list of str
        Star fields left out of a chip's fit, and why (their stars carry
        ``STAR_REJECTED``); a chip no field could fit has no model (objects
        there are flagged ``PSF_INVALID``).
    """

    notes = ()

    kind = "pixel"
    columns = PSF_COLUMNS

    def __init__(self, model, omega_star, distortion, instrument=WFPC2, stars=None, images=None, gains=None):
        self.model = model
        self.omega_star = float(omega_star)
        self.distortion = str(distortion)
        self.instrument = instrument
        self.chips = sorted(model.fields)
        self.stars = stars
        self._images = images
        self._gains = gains

    @classmethod
    def fit_stars(cls, stars, params, *, chips, chip_shape, images=None, gains=None):
        if not images:
            raise DataError("the pixel PSF model is fitted to the stars' pixels: no star images given")
        instrument = getattr(chip_shape, "__self__", WFPC2)
        return cls._fit(stars, chips, images, params.omega_star, params.distortion, instrument, gains)

    @classmethod
    def _fit(cls, stars, chips, images, omega_star, distortion, instrument, gains=None):
        gains = dict(gains or {})
        stars = stars.copy()
        chip = np.asarray(stars["chip"], int)
        field = np.asarray(stars["field"]) if "field" in stars.colnames else np.full(len(stars), "")
        flags = np.asarray(stars["flags"], np.int64)
        used = np.zeros(len(stars), bool)
        fields, notes = {}, []
        for c in chips:
            parts = []
            for name in np.unique(field[chip == c]):
                rows = np.flatnonzero((chip == c) & (field == name))
                field_images = images.get(name) if name else next(iter(images.values()))
                if field_images is None or c not in field_images:
                    raise DataError(f"star field {name!r}: no image of chip {c} for the pixel PSF model")
                image, _, sigma = _field_image(field_images, c)
                # the stars' photon noise joins the sky's where the manifest gives the gain
                gain = gains.get(name) if name else (next(iter(gains.values())) if len(gains) == 1 else None)
                try:
                    fit = PixelPSFModel.fit({c: image}, stars[rows], order=PIXEL_ORDER,
                                            variances={c: sigma**2},
                                            gains=None if gain is None else {c: float(gain)})
                except FitError as exc:  # too few stars here: the other fields carry the chip
                    notes.append(f"chip {c}, star field {str(name)!r}: not used ({exc})")
                    flags[rows] |= np.where(flags[rows] == 0, fl.STAR_REJECTED, 0)
                    continue
                result = fit.stars
                used[rows] = np.asarray(result["used"], bool)
                # the pixel fit's own rejections (outliers, unusable stamps) flag the star
                flags[rows] |= np.where(np.asarray(result["used"], bool) | (flags[rows] != 0), 0,
                                        np.asarray(result["flags"], np.int64) | fl.STAR_REJECTED)
                parts.append((fit.fields[c], int(used[rows].sum())))
            if not parts:
                continue
            total = sum(n for _, n in parts)
            first = parts[0][0]
            terms = sum(f.terms_images * n for f, n in parts) / total
            fields[c] = type(first)(terms, first.order, first.oversampling, first.size, first.shape,
                                    band_limit=first.band_limit)
        if not fields:
            raise FitError("pixel PSF model: no chip could be fitted (" + "; ".join(notes) + ")")
        stars["used"] = used
        stars["flags"] = flags
        model = cls(PixelPSFModel(fields), omega_star, distortion, instrument, stars=stars, images=images,
                    gains=gains)
        model.notes = notes
        return model

    def field(self, chip):
        """The chip's :class:`ksbcore.epsf.PixelPSFField` (None if not fitted)."""
        return self.model.fields.get(int(chip))

    def evaluate(self, chip, x, y):
        x = np.atleast_1d(np.asarray(x, float))
        y = np.atleast_1d(np.asarray(y, float))
        x, y = np.broadcast_arrays(x, y)
        chip = np.broadcast_to(np.asarray(chip), x.shape)
        n = x.size
        star = Table({name: np.full(n, np.nan) for name in ("j11", "j12", "j22", "j1111", "j1112", "j1122",
                                                             "j1222", "j2222")})
        star["flags"] = np.full(n, fl.PSF_INVALID, np.int64)
        # The model is measured as a star at (x, y) would be: at that position's sub-pixel
        # offset from its pixel centre (_star_moments).  Where a chip's PSF does not vary
        # (order 0), the image is that of the chip centre for every position on the chip
        # (off-chip positions stay invalid).
        where = np.arange(n)
        with np.errstate(invalid="ignore"):
            offset = np.stack([x - np.floor(x + 0.5), y - np.floor(y + 0.5)], -1)
        sample_x, sample_y = x.copy(), y.copy()
        for c, field in self.model.fields.items():
            if field.order == 0:
                sample_x[chip == c], sample_y[chip == c] = (field.shape[1] - 1) / 2, (field.shape[0] - 1) / 2
        with np.errstate(invalid="ignore"):
            on = np.isin(chip, list(self.model.fields)) & np.isfinite(x) & np.isfinite(y)
            for c, field in self.model.fields.items():
                ny, nx = field.shape
                on &= (chip != c) | ((x >= -0.5) & (x <= nx - 0.5) & (y >= -0.5) & (y <= ny - 0.5))
        good = where[on]
        for start in range(0, good.size, _CHUNK):
            rows = good[start:start + _CHUNK]
            pairs = np.stack([np.asarray(chip[rows], float), sample_x[rows], sample_y[rows],
                              offset[rows, 0], offset[rows, 1]], -1)
            unique, inverse = np.unique(pairs, axis=0, return_inverse=True)
            images, _ = self.model.evaluate(unique[:, 0].astype(int), unique[:, 1], unique[:, 2])
            measured = _star_moments(images, next(iter(self.model.fields.values())).oversampling,
                                     self.omega_star, unique[:, 3:5])
            for name in star.colnames:
                star[name][rows] = np.asarray(measured[name])[inverse.ravel()]
        from .pointing import camera_phi  # pointing -> params -> strategies -> here: a cycle at import

        psf = psf_moments(star, self.omega_star, method=Method.IMPROVED.value)
        phi = camera_phi(chip, x, y, self.distortion, self.instrument)
        if phi is not None:
            psf = correct_psf_distortion(psf, phi)
        table = Table({"x": x.copy(), "y": y.copy(), "chip": np.array(chip)})
        for name in (*self.columns, "g", "e1", "e2"):
            table[name] = psf[name]
        table["flags"] = np.asarray(psf["flags"], np.int64)
        return table

    def refit(self, stars):
        if self._images is None:
            raise DataError("this pixel PSF model carries no star images; refit it from the data set")
        stars = stars.copy()
        stars["flags"] = np.zeros(len(stars), np.int64)  # the subset is the caller's choice
        chips = [c for c in self.chips if np.any(np.asarray(stars["chip"]) == c)]
        return self._fit(stars, chips, self._images, self.omega_star, self.distortion, self.instrument,
                         self._gains)

    def chip_summary(self, chip):
        return {"order": self.field(chip).order, "n_terms": len(self.field(chip).terms_images)}

    def to_table(self):
        table = self.model.to_table()
        table.meta.update(psf_field=self.kind, omega_star=self.omega_star, distortion=self.distortion,
                          instrument=self.instrument.name)
        return table

    @classmethod
    def from_table(cls, table):
        camera = instruments.get(table.meta.get("instrument", WFPC2.name))
        return cls(PixelPSFModel.from_table(table), table.meta["omega_star"], table.meta["distortion"], camera)


class ExactStrategy(CorrectionStrategy):
    """``method="exact"`` (module docstring)."""

    name = Method.EXACT.value
    psf_field = PixelField.kind
    measures_through_psf = True

    def measure(self, images, catalogue, omega, name, *, psf_model=None, noise_bias=False):
        """As the base class; ``noise_bias`` (False, True or a ``Params.noise_bias`` value) adds
        each galaxy's noise bias (:func:`ksbcore.measure_deconvolved`; ``"renoise"`` seeded
        ``(RENOISE_SEED, chip)``, :mod:`ksbcore.renoise`)."""
        if not isinstance(psf_model, PixelField):
            raise DataError(f"method='exact' measures through the pixel PSF model, got {type(psf_model).__name__}")

        def measure_chip(chip, image, x, y, omega, variance):
            field = psf_model.field(chip)
            if field is not None:
                return measure_deconvolved(image, x, y, omega, field, oversampling=field.oversampling,
                                           variance=variance, noise_bias=noise_bias, seed=(RENOISE_SEED, int(chip)))
            # no PSF model on this chip: flagged, never measured with another's
            table = Table({"x": np.full(x.size, np.nan), "y": np.full(x.size, np.nan)})
            for col in ("flux", "j11", "j12", "j22", "j1111", "j1112", "j1122", "j1222", "j2222", "d2",
                        "e1", "e2", "lam", "mu1", "mu2", "nu1", "nu2", "flux_err", "e1_err", "e2_err", "omega_t",
                        *(NOISE_BIAS_COLUMNS if noise_bias else ())):
                table[col] = np.full(x.size, np.nan)
            table["omega"] = omega
            table["x_input"], table["y_input"] = x, y
            table["n_iter"] = np.zeros(x.size, int)
            table["stamp"] = np.zeros(x.size, int)
            table["flags"] = np.full(x.size, fl.PSF_INVALID, np.int64)
            return table
        return measure_field(images, catalogue, omega, name, measure_chip=measure_chip)

    def star_psf(self, stars, omega_star):
        return psf_moments(stars, omega_star, method=Method.IMPROVED.value)

    def correct(self, moments, psf, phi, stages):
        Stage.parse(stages)
        if "omega_t" not in moments.colnames:  # stars (not deconvolved): the improved chain
            tables = correct_stages(moments, psf, phi=phi, stages=stages, method=Method.IMPROVED.value)
            return {Stage.parse(key): table for key, table in tables.items() if key != Stage.RAW.key}
        tables = correct_stages(moments, None, phi=phi, stages="d", method=Method.IMPROVED.value)
        camera = tables[Stage.D.key]
        # the deconvolved moments are PSF-free: stages a and i leave them as they are
        return {stage: camera for stage in Stage.upto(stages) if stage is not Stage.RAW}


register_strategy(ExactStrategy())
