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

from . import diagnostics as dg
from . import flags as F
from . import instrument as instruments
from . import products
from . import psfmodel
from . import strategies
from .cache import LRUCache
from .archival.lensing import write_shear_catalogue
from .errors import DataError
from .io import Dataset, load_dataset, sample_data_path
from .measure import measure_field, sky_and_noise
from .noise_bias import in_effect, per_galaxy
from .outputs import RUN_KIND, ResultSet, write_run_products
from .params import DISTORTION_NONE, Params
from .pointing import camera_phi, correct_pointing, galaxy_omega, measure_pointing, positions, process_pointing
from .products import Result
from .psf import correct_psf_distortion
from .selection import neighbour_contamination, select_stars
from .shear import shear_table
from .tables import stack

__all__ = ["Params", "Pipeline", "Result", "measure_pointing", "correct_pointing", "process_pointing",
           "galaxy_omega", "select_stars", "neighbour_contamination", "sky_and_noise", "run_to_directory",
           "sample_data_path", "DISTORTION_NONE", "CACHE_PER_KIND", "CACHE_BYTES_PER_KIND"]

#: Entries kept per kind of cached intermediate (least recently used dropped).
CACHE_PER_KIND = 16
#: ... and at most this many bytes of arrays per kind (the newest kept whatever its size): 16
#: galaxy tables of a 200-pointing survey are 700 MB (a dashboard server at 970 MB RSS), of
#: the sample data 16 MB.
CACHE_BYTES_PER_KIND = 256 * 2**20


class Pipeline:
    """The whole chain on one data set, with every intermediate cached.

    Parameters
    ----------
    data : str, Path, Dataset or None
        A data-set directory (with ``dataset.toml``), a loaded
        :class:`ksbcore.io.Dataset`, or None for the shipped sample data.
    pointing_map : callable, optional
        ``pointing_map(dataset, psf_model, params)`` returns every pointing's
        corrected catalogue, stacked in manifest order: what the in-process
        chain computes, computed elsewhere, e.g. one task per pointing on a
        dask cluster (:class:`ksbcore.distributed.PointingMapper`).  The PSF
        model is still fitted here, once.  Default: in process.
    moment_map : callable, optional
        ``moment_map(dataset, psf_model, params)`` returns every pointing's
        measured galaxy moments (:meth:`galaxy_moments`), stacked in manifest
        order, computed elsewhere (a dask cluster:
        :func:`ksbcore.distributed.moment_mapper`); they are corrected here.
        For a dashboard: a new weight rule re-measures on the cluster, a new
        PSF (omega*, fit order) only re-corrects the cached moments here (0.4
        s for 67,000 galaxies, where the whole pointings sent again took
        tens of seconds).  Not with ``pointing_map``.

    Raises
    ------
    DataError
        No sample data shipped (None given), or a bad data set.
    """

    def __init__(self, data=None, *, pointing_map=None, moment_map=None):
        if pointing_map is not None and moment_map is not None:
            raise DataError("give a pipeline a pointing_map or a moment_map, not both")
        if data is None:
            path = sample_data_path()
            if not (path / "dataset.toml").is_file():
                raise DataError(f"{path}: the sample data are not there (regenerate them with "
                                "`ksbcore simulate`, or give a data directory)")
            data = path
        self.dataset = data if isinstance(data, Dataset) else load_dataset(data)
        #: the camera of the data set (its manifest's ``instrument``)
        self.instrument = instruments.get(self.dataset.instrument)
        self._caches = {}
        self._caches_lock = threading.Lock()
        #: how many times each expensive step ran (for tests and profiling)
        self.calls = {"measure_stars": 0, "measure_galaxies": 0, "fit_psf": 0, "correct": 0}
        #: ``pointing_map(dataset, psf_model, params)``: every pointing measured and
        #: corrected elsewhere (:class:`ksbcore.distributed.PointingMapper`); None: here
        self.pointing_map = pointing_map
        #: ``moment_map(dataset, psf_model, params)``: every pointing measured elsewhere; None: here
        self.moment_map = moment_map

    # -- cache plumbing
    def _cached(self, kind, key, make):
        """``make()`` once per (kind, key); each kind an LRU of CACHE_PER_KIND entries
        (locked per key, so sessions asking for different things run in parallel)."""
        with self._caches_lock:
            cache = self._caches.get(kind)
            if cache is None:
                cache = self._caches[kind] = LRUCache(CACHE_PER_KIND, CACHE_BYTES_PER_KIND)
        return cache.get(key, make)

    def derived(self, kind, key, make):
        """``make()`` once per (kind, key) in this pipeline's cache: for products
        computed from its intermediates elsewhere (:mod:`ksbcore.psfqa`,
        :mod:`ksbcore.method_bias`), which are then cleared with them."""
        return self._cached(("derived", kind), key, make)

    def field_images(self, name):
        """The images of a field (chip -> ChipImage), read once and cached (read-only).
        Their pixels keep the file's float type (float32 for WFPC2 files): every
        measurement converts them to float64 (exactly) as it reads them."""
        return self._field_inputs(name)[0]

    def _field_inputs(self, name):
        return self._cached("inputs", name, lambda: self._read_inputs(name))

    def _read_inputs(self, name):
        spec = self.dataset.field(name)
        # positions off the chip are flagged OFF_IMAGE per object, not an error;
        # float32 stays float32: a long-lived server holds every field's images
        return spec.read_images(dtype=None), spec.read_catalogue()

    def _keeps_every_field(self):
        """Can the inputs cache hold the images of every field at once?  A data set of more
        (a survey of 200 pointings) has its pointings read afresh for each measurement: they
        are measured in order, so each would be dropped before it is asked for again, and on
        its way the star fields' images would go too (117 MB of 16 pointings' images kept
        for nothing on the 200-pointing survey)."""
        return len(self.dataset.fields) <= CACHE_PER_KIND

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

    def resolve(self, params=Params()):
        """``params`` for this data set: the star fields found
        (:meth:`star_fields`) and, where the defaults are WFPC2's and the data
        set's instrument is another, its science chips and default distortion.

        Raises
        ------
        DataError
            Chips or a distortion solution the instrument does not have.
        """
        camera, defaults = self.instrument, Params()
        chips, distortion = params.chips, params.distortion
        if chips == defaults.chips and not set(chips) <= set(camera.chips):
            chips = camera.science_chips
        if distortion == defaults.distortion and distortion not in camera.distortion_solutions:
            distortion = camera.default_distortion
        camera.check_chips(chips)
        camera.check_distortion(distortion)
        resolved = {"star_fields": self.star_fields(params), "chips": chips, "distortion": distortion}
        if all(getattr(params, k) == v for k, v in resolved.items()):
            return params
        return dataclasses.replace(params, **resolved)

    def _psf_key(self, params):
        return params.key("psf_model")

    def star_moments(self, field, omega_star):
        """Moments of a star (or model-PSF) field's stars at weight ``omega_star``
        (pixels), in catalogue order; cached on (field, omega_star)."""
        def make():
            images, catalogue = self._field_inputs(field)
            self.calls["measure_stars"] += 1
            return measure_field(images, catalogue, float(omega_star), field)
        return self._cached("star_moments", (field, float(omega_star)), make)

    def _psf_stars_field(self, field, params):
        params = self.resolve(params)

        def make():
            stars = self.star_moments(field, params.omega_star)
            images, catalogue = self._field_inputs(field)
            psf = strategies.get(params.method).star_psf(stars, params.omega_star)
            x, y = positions(stars)
            phi = camera_phi(stars["chip"], x, y, params.distortion, self.instrument)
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
        params = self.resolve(params)
        return stack([self._psf_stars_field(f, params) for f in params.star_fields])

    def fitted_psf(self, params=Params()):
        """The PSF model fitted to the selected stars (a polynomial of
        ``fit_order`` per chip and moment component); cached on
        ``params.key("psf_model")`` (star fields, omega_star, selection,
        method, distortion, fit_order, clip_sigma, chips)."""
        params = self.resolve(params)
        fields = params.star_fields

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
            model = psfmodel.get(strategies.get(params.method).psf_field)
            images = {f: self._field_inputs(f)[0] for f in fields}
            gains = {f: self.dataset.field(f).meta.get("gain_e_per_dn") for f in fields}
            return model.fit_stars(stars, params, chips=chips, chip_shape=self.instrument.chip_shape, images=images,
                                   gains=gains)
        return self._cached("psf_model", self._psf_key(params), make)

    # -- galaxies
    def galaxy_moments(self, params=Params()):
        """Measured moments of every galaxy of every pointing, with ``pointing``
        and ``field`` columns; cached on the weight-rule parameters only (and
        the PSF model's, for a method that measures through it)."""
        params = self.resolve(params)
        through_psf = strategies.get(params.method).measures_through_psf

        def make():
            pieces = []
            psf_model = self.fitted_psf(params) if through_psf else None
            if self.moment_map is not None:  # the same table, pointing by pointing on a cluster
                return self.moment_map(self.dataset, psf_model, params)
            for spec in self.dataset.of_kind("galaxies"):
                # read once and kept for re-measuring, where every field's images fit the cache
                read = self._field_inputs if self._keeps_every_field() else self._read_inputs
                images, catalogue = read(spec.name)
                self.calls["measure_galaxies"] += 1
                table = measure_pointing(images, catalogue, params, psf_model)
                table["pointing"] = np.full(len(table), str(spec.meta.get("pointing", spec.name)))
                table["field"] = np.full(len(table), spec.name)
                pieces.append(table)
            if not pieces:
                raise DataError(f"{self.dataset.path}: no galaxy fields in the data set")
            return stack(pieces)
        # renoise_selection measures as renoise (its response is the sample's): one measurement for both
        measured_as = {"noise_bias": per_galaxy(params.noise_bias)}
        key = params.key("corrected", **measured_as) if through_psf else params.key("galaxy_moments", **measured_as)
        return self._cached("galaxy_moments", key, make)

    def _corrected(self, params):
        params = self.resolve(params)

        def make():
            if self.pointing_map is not None:  # the same table, pointing by pointing on a cluster
                self.calls["correct"] += 1
                return self.pointing_map(self.dataset, self.fitted_psf(params), params)
            moments = self.galaxy_moments(params)
            self.calls["correct"] += 1
            table = correct_pointing(moments, self.fitted_psf(params), params, instrument=self.instrument)
            table.add_column(moments["pointing"], name="pointing", index=0)
            table.add_column(moments["field"], name="field", index=1)
            return table
        return self._cached("corrected", params.key("corrected"), make)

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
        params = self.resolve(params)
        return products.with_subsamples(self._corrected(params), params)

    # -- the other tables of a Result
    def distortion_grid(self, params=Params()):
        """Camera distortion ellipticity (eq:epsilon_phi) on a grid of every
        chip in ``params.chips``: ``chip, x, y, e1, e2, e1r, e2r``."""
        params = self.resolve(params)
        return self._cached("distortion", params.values("distortion", "chips"),
                            lambda: products.distortion_grid(params.chips, params.distortion, self.instrument))

    def psf_grid(self, params=Params()):
        """The fitted PSF on a grid: ``chip, x, y, g, e1, e2, e1r, e2r, flags``."""
        params = self.resolve(params)
        return self._cached("psf_grid", self._psf_key(params),
                            lambda: products.psf_grid(self.fitted_psf(params), params.chips, self.instrument))

    def stars(self, params=Params()):
        """Star field -> star table of :attr:`Result.stars` (raw and
        self-corrected with the PSF model, stages d, a)."""
        params = self.resolve(params)

        def make():
            model = self.fitted_psf(params)
            out = {}
            for spec in self.dataset.of_kind("stars"):
                moments = self.star_moments(spec.name, params.omega_star)
                psf_stars = self._psf_stars_field(spec.name, params)
                table = correct_pointing(moments, model, params, stages="da", instrument=self.instrument)
                table["flags"] = np.asarray(table["flags"], np.int64) | np.asarray(psf_stars["flags"], np.int64)
                table["selected"] = psf_stars["selected"]
                table["snr"] = psf_stars["snr"]
                out[spec.name] = table
            return out
        return self._cached("stars", self._psf_key(params), make)

    def model_psf_by_focus(self, params=Params()):
        """Focus label -> model-PSF stars (the data set's ``model_psf`` fields) measured
        at ``omega_star`` (raw)."""
        def make():
            out = {}
            for spec in self.dataset.of_kind("model_psf"):
                focus = spec.meta.get("focus_um")
                label = f"{float(focus):+.1f}um" if focus is not None else spec.name
                out[label] = products.model_psf_table(self.star_moments(spec.name, params.omega_star),
                                                      self.instrument)
            return out
        return self._cached("model_psf", params.key("star_moments"), make)

    def shear_table(self, galaxies, params=Params()):
        """``shear.ecsv`` of ``galaxies`` (:func:`ksbcore.shear.shear_table`
        with the ``shear_sample`` galaxies, the data set's truth if any, and
        ``noise_bias`` where it applies: method ``exact``)."""
        params = self.resolve(params)
        return shear_table(galaxies, chips=params.chips, e_max=params.e_max, sample=params.shear_sample,
                           truth=self.dataset.read_truth(), noise_bias=in_effect(params),
                           size_cuts=(params.small_range, params.large_min))

    def run(self, params=Params()):
        """The whole chain for ``params``: a :class:`Result` (cached on the
        resolved params, which it holds: :meth:`resolve`)."""
        params = self.resolve(params)

        def make():
            fields = params.star_fields
            distortion = self.distortion_grid(params)
            stars = self.stars(params)
            model_psf_by_focus = self.model_psf_by_focus(params)
            galaxies = self.galaxies(params)
            stats = dg.stats_table(distortion, stars, model_psf_by_focus, galaxies, star_fields=fields,
                                   chips=params.chips, e_max=params.e_max, centers=self.instrument.centers)
            profiles = products.profiles(distortion, stars, model_psf_by_focus, galaxies, fields, params,
                                         self.instrument)
            meta = {"dataset": self.dataset.name, "simulated": self.dataset.simulated,
                    "description": self.dataset.description, "star_fields": fields,
                    "instrument": self.instrument.name}
            return Result(params=params, distortion=distortion, stars=stars, psf_grid=self.psf_grid(params),
                          model_psf_by_focus=model_psf_by_focus, galaxies=galaxies, stats=stats,
                          shear=self.shear_table(galaxies, params), profiles=profiles, meta=meta,
                          fitted_psf=self.fitted_psf(params))
        return self._cached("run", params, make)

    def clear_cache(self):
        """Forget every cached intermediate (e.g. after the files changed)."""
        with self._caches_lock:
            for cache in self._caches.values():
                cache.clear()


def run_to_directory(data, out, params=Params(), progress=None, overwrite=False, pointing_map=None):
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
    pointing_map : callable, optional
        Measures and corrects the pointings elsewhere (see :class:`Pipeline`;
        ``ksbcore run --scheduler/--workers``); the products are the same.

    Returns
    -------
    Result
    """
    say = progress or (lambda message: None)
    say("reading the data set")
    pipe = Pipeline(data, pointing_map=pointing_map)
    with ResultSet(out, kind=RUN_KIND, overwrite=overwrite, inputs=[pipe.dataset.path]) as result_set:
        if pipe.dataset.simulated:
            say(f"data set {pipe.dataset.name!r} is simulated (not archival HST data)")
        say("measuring stars and fitting the PSF model")
        pipe.fitted_psf(params)
        if pointing_map is None:
            say("measuring galaxies")
            pipe.galaxy_moments(params)
        else:
            say(f"measuring and correcting {len(pipe.dataset.of_kind('galaxies'))} pointings on the cluster")
            pipe.galaxies(params)
        say("correcting galaxies and computing statistics")
        result = pipe.run(params)
        say(f"writing results to {out}")
        write_run_products(result_set, result, result.params)  # the parameters used (Pipeline.resolve)
        write_shear_catalogue(result_set, result, pipe.dataset, result.params)
    return result
