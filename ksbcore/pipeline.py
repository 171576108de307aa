"""The whole RRG chain on a data set, every stage kept, cached for cheap re-runs.

::

    star fields  --measure (omega_*)--> star moments --strategy.star_psf, camera correction,
                 selection--> PSF stars --PSFFieldModel.fit--> PSF model per chip
    galaxy field --measure (weight rule)--> galaxy moments --correct d, a, i
                 (PSF model, camera phi)--> corrected catalogue, every stage
    corrected catalogue --subsamples, chip averages, shear--> stats.ecsv, shear.ecsv

The pieces live by responsibility: :mod:`ksbcore.params` (the parameters),
:mod:`ksbcore.selection` (which stars), :mod:`ksbcore.measure` (a field's
moments after the sky), :mod:`ksbcore.pointing` (the pure per-pointing work),
:mod:`ksbcore.products` (the result tables), :mod:`ksbcore.shear` (the shear
table); this module holds the cache and the orchestration.

Caching
    :class:`Pipeline` keeps each intermediate in a bounded
    :class:`ksbcore.cache.LRUCache` per kind (:data:`CACHE_PER_KIND` entries),
    keyed by :meth:`ksbcore.params.Params.key` on the parameters it depends
    on, never on arrays.  Measurements are cached apart from corrections: a
    new ``e_max``, size bound or ``radial_bins`` re-measures and re-corrects
    nothing; a new ``fit_order`` re-fits the PSF model and re-corrects, but
    measures nothing; only ``omega_star`` (stars) and the weight-rule
    parameters (galaxies) re-measure.  Returned tables are shared with the
    cache: treat them as read-only (copy before changing them).

Conventions (pixels, e, gamma, rotated e) are in :mod:`ksbcore.conventions`.
"""

import dataclasses
import threading

import numpy as np
from astropy.table import vstack

from . import diagnostics as dg
from . import flags as F
from . import products
from . import strategies
from .cache import LRUCache
from .archival.lensing import write_shear_catalogue
from .errors import DataError
from .io import Dataset, load_dataset, sample_data_path
from .measure import measure_field, sky_and_noise
from .outputs import RUN_KIND, ResultSet, write_run_products
from .params import DISTORTION_NONE, Params
from .pointing import camera_phi, correct_pointing, galaxy_omega, measure_pointing, positions, process_pointing
from .products import Result
from .psf import correct_psf_distortion
from .psffield import PSFFieldModel
from .selection import neighbour_contamination, select_stars
from .shear import shear_table

__all__ = ["Params", "Pipeline", "Result", "measure_pointing", "correct_pointing", "process_pointing",
           "galaxy_omega", "select_stars", "neighbour_contamination", "sky_and_noise", "run_to_directory",
           "sample_data_path", "DISTORTION_NONE", "CACHE_PER_KIND"]

#: Entries kept per kind of cached intermediate (least recently used dropped).
CACHE_PER_KIND = 16


class Pipeline:
    """The whole chain on one data set, with every intermediate cached.

    Parameters
    ----------
    data : str, Path, Dataset or None
        A data-set directory (with ``dataset.toml``), a loaded
        :class:`ksbcore.io.Dataset`, or None for the shipped sample data.

    Raises
    ------
    DataError
        No sample data shipped (None given), or a bad data set.
    """

    def __init__(self, data=None):
        if data is None:
            path = sample_data_path()
            if not (path / "dataset.toml").is_file():
                raise DataError(f"{path}: the sample data are not there (regenerate them with "
                                "`ksbcore simulate`, or give a data directory)")
            data = path
        self.dataset = data if isinstance(data, Dataset) else load_dataset(data)
        self._caches = {}
        self._caches_lock = threading.Lock()
        #: how many times each expensive step ran (for tests and profiling)
        self.calls = {"measure_stars": 0, "measure_galaxies": 0, "fit_psf": 0, "correct": 0}

    # -- cache plumbing
    def _cached(self, kind, key, make):
        """``make()`` once per (kind, key); each kind an LRU of CACHE_PER_KIND entries
        (locked per key, so sessions asking for different things run in parallel)."""
        with self._caches_lock:
            cache = self._caches.get(kind)
            if cache is None:
                cache = self._caches[kind] = LRUCache(CACHE_PER_KIND)
        return cache.get(key, make)

    def _field_inputs(self, name):
        def read():
            spec = self.dataset.field(name)
            # positions off the chip are flagged OFF_IMAGE per object, not an error
            return spec.read_images(), spec.read_catalogue()
        return self._cached("inputs", name, read)

    # -- stars
    def star_fields(self, params=Params()):
        """The star fields the PSF model combines (see :attr:`Params.star_fields`)."""
        available = [f.name for f in self.dataset.of_kind("stars")]
        wanted = list(params.star_fields)
        missing = [n for n in wanted if n not in available]
        if not missing and wanted:
            return tuple(wanted)
        if tuple(wanted) in (Params().star_fields, ()) and available:
            return tuple(available)
        raise DataError(f"{self.dataset.path}: star field(s) {', '.join(missing) or '(none)'} not in the data set "
                        f"(has {', '.join(available) or 'no star fields'})")

    def _psf_key(self, params):
        return params.key("psf_model", star_fields=self.star_fields(params))

    def star_moments(self, field, omega_star):
        """Moments of a star (or model-PSF) field's stars at weight ``omega_star``
        (pixels), in catalogue order; cached on (field, omega_star)."""
        def make():
            images, catalogue = self._field_inputs(field)
            self.calls["measure_stars"] += 1
            return measure_field(images, catalogue, float(omega_star), field)
        return self._cached("star_moments", (field, float(omega_star)), make)

    def _psf_stars_field(self, field, params):
        def make():
            stars = self.star_moments(field, params.omega_star)
            images, catalogue = self._field_inputs(field)
            psf = strategies.get(params.method).star_psf(stars, params.omega_star)
            x, y = positions(stars)
            phi = camera_phi(stars["chip"], x, y, params.distortion)
            if phi is not None:
                psf = correct_psf_distortion(psf, phi)
            flags, snr = select_stars(stars, catalogue, images, params, self.dataset.field(field).meta)
            psf["flags"] = np.asarray(psf["flags"], np.int64) | flags
            psf["snr"] = snr
            psf["field"] = np.full(len(psf), field)
            psf["chip"] = stars["chip"]
            psf["x"], psf["y"] = x, y
            psf["selected"] = (np.asarray(psf["flags"]) == 0) & np.isin(psf["chip"], params.chips)
            return psf
        # the selection flag "selected" also depends on the chips
        return self._cached("psf_stars", (field, params.key("psf_stars"), params.chips), make)

    def psf_stars(self, params=Params()):
        """PSF moments of the stars of every field combined into the model:
        the method's star PSF (:meth:`ksbcore.strategies.CorrectionStrategy.star_psf`,
        e.g. :func:`ksbcore.psf.psf_moments`) at ``omega_star``, corrected for the
        camera distortion (:func:`ksbcore.psf.correct_psf_distortion`), with
        the selection flags (:func:`ksbcore.selection.select_stars`) and columns ``field, snr,
        selected``."""
        fields = self.star_fields(params)
        return vstack([self._psf_stars_field(f, params) for f in fields], metadata_conflicts="silent")

    def psf_model(self, params=Params()):
        """The PSF model fitted to the selected stars (a polynomial of
        ``fit_order`` per chip and moment component); cached on
        ``params.key("psf_model")`` (star fields, omega_star, selection,
        method, distortion, fit_order, clip_sigma, chips)."""
        fields = self.star_fields(params)

        def make():
            stars = self.psf_stars(params)
            # rejected stars stay in the fit input (flagged), so the model's
            # residual tables show them; chips without stars are not fitted
            stars["flags"] = np.where(stars["selected"], stars["flags"], stars["flags"] | F.STAR_REJECTED)
            chips = [c for c in params.chips if np.any(np.asarray(stars["chip"]) == c)]
            if not chips:
                raise DataError(f"{self.dataset.path}: no stars on chips {list(params.chips)} in "
                                f"{', '.join(fields)}")
            self.calls["fit_psf"] += 1
            return PSFFieldModel.fit(stars, order=int(params.fit_order), clip_sigma=params.clip_sigma, chips=chips)
        return self._cached("psf_model", self._psf_key(params), make)

    # -- galaxies
    def galaxy_moments(self, params=Params()):
        """Measured moments of every galaxy of every pointing, with ``pointing``
        and ``field`` columns; cached on the weight-rule parameters only."""
        def make():
            pieces = []
            for spec in self.dataset.of_kind("galaxies"):
                images, catalogue = spec.read_images(), spec.read_catalogue()
                self.calls["measure_galaxies"] += 1
                table = measure_pointing(images, catalogue, params)
                table["pointing"] = np.full(len(table), str(spec.meta.get("pointing", spec.name)))
                table["field"] = np.full(len(table), spec.name)
                pieces.append(table)
            if not pieces:
                raise DataError(f"{self.dataset.path}: no galaxy fields in the data set")
            return vstack(pieces, metadata_conflicts="silent")
        return self._cached("galaxy_moments", params.key("galaxy_moments"), make)

    def _corrected(self, params):
        def make():
            moments = self.galaxy_moments(params)
            self.calls["correct"] += 1
            table = correct_pointing(moments, self.psf_model(params), params)
            table.add_column(moments["pointing"], name="pointing", index=0)
            table.add_column(moments["field"], name="field", index=1)
            return table
        return self._cached("corrected", params.key("corrected", star_fields=self.star_fields(params)), make)

    def galaxies(self, params=Params()):
        """Every galaxy at every stage, with the subsamples of ``params``.

        Columns: ``pointing, field, id, chip, x, y, omega, flux, mag, area, d2,
        dprime`` (observed d' = sqrt(d2) of the raw moments, pixels), raw
        ``e1, e2`` and ``e1_d, e2_d``, ``e1_da, e2_da``, ``e1_dai, e2_dai``,
        each with its ``e1r*, e2r*``; ``omega_g``; the final stage's spinors
        ``lam_final ... nu2_final``; ``psf_g, psf_e1, psf_e2`` (PSF model at
        the galaxy); ``ephi1, ephi2`` (camera distortion ellipticity);
        ``e1_comb, e2_comb`` (eq:comb); ``flags``; and the boolean size
        subsamples ``small`` and ``large`` of
        :func:`ksbcore.products.with_subsamples`.  The ``|e| < e_max`` cut
        depends on the stage and is applied where the stage is used (stats,
        profiles, shear).  A fresh table each call (the cached correction is
        not touched).
        """
        return products.with_subsamples(self._corrected(params), params)

    # -- the other tables of a Result
    def distortion_grid(self, params=Params()):
        """Camera distortion ellipticity (eq:epsilon_phi) on a grid of every
        chip in ``params.chips``: ``chip, x, y, e1, e2, e1r, e2r``."""
        return self._cached("distortion", params.values("distortion", "chips"),
                            lambda: products.distortion_grid(params.chips, params.distortion))

    def psf_grid(self, params=Params()):
        """The fitted PSF on a grid: ``chip, x, y, g, e1, e2, e1r, e2r, flags``."""
        return self._cached("psf_grid", self._psf_key(params),
                            lambda: products.psf_grid(self.psf_model(params), params.chips))

    def stars(self, params=Params()):
        """Star field -> star table of :attr:`Result.stars` (raw and
        self-corrected with the PSF model, stages d, a)."""
        def make():
            model = self.psf_model(params)
            out = {}
            for spec in self.dataset.of_kind("stars"):
                moments = self.star_moments(spec.name, params.omega_star)
                psf_stars = self._psf_stars_field(spec.name, params)
                table = correct_pointing(moments, model, params, stages="da")
                table["flags"] = np.asarray(table["flags"], np.int64) | np.asarray(psf_stars["flags"], np.int64)
                table["selected"] = psf_stars["selected"]
                table["snr"] = psf_stars["snr"]
                out[spec.name] = table
            return out
        return self._cached("stars", self._psf_key(params), make)

    def model_psf(self, params=Params()):
        """Focus label -> model-PSF stars measured at ``omega_star`` (raw)."""
        def make():
            out = {}
            for spec in self.dataset.of_kind("model_psf"):
                focus = spec.meta.get("focus_um")
                label = f"{float(focus):+.1f}um" if focus is not None else spec.name
                out[label] = products.model_psf_table(self.star_moments(spec.name, params.omega_star))
            return out
        return self._cached("model_psf", params.key("star_moments"), make)

    def shear_table(self, galaxies, params=Params()):
        """``shear.ecsv`` of ``galaxies`` (:func:`ksbcore.shear.shear_table`
        with the ``shear_sample`` galaxies, the data set's truth if any)."""
        return shear_table(galaxies, chips=params.chips, e_max=params.e_max, sample=params.shear_sample,
                           truth=self.dataset.read_truth())

    def run(self, params=Params()):
        """The whole chain for ``params``: a :class:`Result` (cached on params)."""
        def make():
            fields = self.star_fields(params)
            distortion = self.distortion_grid(params)
            stars = self.stars(params)
            model_psf = self.model_psf(params)
            galaxies = self.galaxies(params)
            stats = dg.stats_table(distortion, stars, model_psf, galaxies, star_fields=fields,
                                   chips=params.chips, e_max=params.e_max)
            profiles = products.profiles(distortion, stars, model_psf, galaxies, fields, params)
            meta = {"dataset": self.dataset.name, "simulated": self.dataset.simulated,
                    "description": self.dataset.description, "star_fields": fields}
            # the Result says which star fields were used (the default names
            # fall back to the data set's own star fields)
            used = dataclasses.replace(params, star_fields=fields)
            return Result(params=used, distortion=distortion, stars=stars, psf_grid=self.psf_grid(params),
                          model_psf=model_psf, galaxies=galaxies, stats=stats,
                          shear=self.shear_table(galaxies, params), profiles=profiles, meta=meta,
                          psf_model=self.psf_model(params))
        return self._cached("run", params, make)

    def clear_cache(self):
        """Forget every cached intermediate (e.g. after the files changed)."""
        with self._caches_lock:
            for cache in self._caches.values():
                cache.clear()


def run_to_directory(data, out, params=Params(), progress=None, overwrite=False):
    """Run the chain on a data set and write its products (``ksbcore run``).

    The products (:func:`ksbcore.outputs.write_run_products`: galaxies.fits,
    stars.fits, psf_model.ecsv, psf_coefficients.ecsv, stats.ecsv,
    shear.ecsv) and the per-galaxy shear catalogue
    (:func:`ksbcore.archival.lensing.write_shear_catalogue`) are written as
    one :class:`ksbcore.outputs.ResultSet`:
    ``out`` is locked and checked before any work, and appears complete or
    not at all.

    Parameters
    ----------
    data : str, Path, Dataset or None
        Data set (None: the shipped sample data).
    out : str or Path
        Output directory (created; an existing result set is replaced only
        with ``overwrite``).
    params : Params
    progress : callable, optional
        Called with a one-line message before each step.
    overwrite : bool
        Replace a previous ``ksbcore run`` result in ``out``.

    Returns
    -------
    Result
    """
    say = progress or (lambda message: None)
    say("reading the data set")
    pipe = Pipeline(data)
    with ResultSet(out, kind=RUN_KIND, overwrite=overwrite, inputs=[pipe.dataset.path]) as result_set:
        if pipe.dataset.simulated:
            say(f"data set {pipe.dataset.name!r} is simulated (not archival HST data)")
        say("measuring stars and fitting the PSF model")
        pipe.psf_model(params)
        say("measuring galaxies")
        pipe.galaxy_moments(params)
        say("correcting galaxies and computing statistics")
        result = pipe.run(params)
        say(f"writing results to {out}")
        write_run_products(result_set, result, params)
        write_shear_catalogue(result_set, result, pipe.dataset, params)
    return result
