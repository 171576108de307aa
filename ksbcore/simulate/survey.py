"""A synthetic survey of many pointings, cheap: :func:`make_survey`
(``ksbcore simulate --survey --pointings N``).

What it reuses
    Everything that costs rendering time.  A survey is a data set whose
    manifest lists ``N`` galaxy pointings, pointing ``k`` (``k = 1..N``)
    being the base data set's galaxy pointing ``((k - 1) mod B) + 1`` of its
    ``B`` pointings: the same image file (its galaxy stamps, PSF, camera
    distortion and noise, as GalSim rendered them), the same catalogue and
    the same input shear (relabelled in the truth table).  The star and
    model-PSF fields are the base's too, so the PSF model is fitted from the
    same stars.  Files are referenced by absolute path (nothing is copied):
    making a survey of any size takes a fraction of a second and a few
    kilobytes, and the base data set must stay where it is.

What it is for
    Throughput: the per-pointing work (reading, measuring, correcting) of an
    ``N``-pointing survey is that of ``N`` real pointings, so wall time and
    memory per worker can be measured against ``N``
    (``benchmarks/scale.py``).  It carries no new shear information: pointing
    ``k`` and ``k + B`` give the same galaxies, and the survey says so in
    its name, description and each field's description.

Streaming: the data set is only a manifest; a run reads one pointing per
task, so the memory of a worker does not grow with ``N``.
"""

from pathlib import Path

import numpy as np
from astropy.table import vstack

from ..errors import DataError
from ..io import load_dataset, sample_data_path, write_manifest
from ..outputs import ResultSet

__all__ = ["make_survey", "MAX_SURVEY_POINTINGS"]

#: Most pointings a survey lists (its manifest is ~0.5 kB per pointing).
MAX_SURVEY_POINTINGS = 100_000
_KIND = "ksbcore simulate --survey"


def _entry(spec, **changes):
    """A manifest entry for a base field, its files by absolute path."""
    entry = {"name": spec.name, "kind": spec.kind, "image": str(Path(spec.image).resolve()),
             "catalogue": str(Path(spec.catalogue).resolve()), **spec.meta}
    entry.update(changes)
    return entry


def make_survey(out_dir, n_pointings, base=None, *, overwrite=False):
    """Write a survey data set of ``n_pointings`` pointings reusing ``base``.

    Parameters
    ----------
    out_dir : str or Path
        Output directory (a new directory, or a previous survey with
        ``overwrite``).
    n_pointings : int
        Number of galaxy pointings, 1 to :data:`MAX_SURVEY_POINTINGS`.
    base : str or Path, optional
        The data set whose pointings and star fields are reused (default the
        shipped sample data); it must have galaxy pointings.
    overwrite : bool
        Replace a previous survey at ``out_dir``.

    Returns
    -------
    Path
        ``out_dir``.
    """
    if (isinstance(n_pointings, bool) or not isinstance(n_pointings, (int, np.integer))
            or not 1 <= n_pointings <= MAX_SURVEY_POINTINGS):
        raise DataError(f"pointings={n_pointings!r}: must be an integer from 1 to {MAX_SURVEY_POINTINGS}")
    base_dir = Path(base) if base is not None else sample_data_path()
    dataset = load_dataset(base_dir)
    pointings = dataset.of_kind("galaxies")
    if not pointings:
        raise DataError(f"{base_dir}: has no galaxy pointings to reuse")
    truth = dataset.read_truth()
    width = max(3, len(str(n_pointings)))
    fields = [_entry(spec) for spec in dataset.fields if spec.kind != "galaxies"]
    truth_rows = []
    for k in range(1, n_pointings + 1):
        spec = pointings[(k - 1) % len(pointings)]
        label = f"{k:0{width}d}"
        source = str(spec.meta.get("pointing", spec.name))
        fields.append(_entry(spec, name=f"s{label}", pointing=label,
                             description=f"survey pointing {label}: the pixels, catalogue and input shear of "
                                         f"{base_dir.name} pointing {source} ({spec.name}), reused"))
        if truth is not None:
            rows = truth[np.asarray(truth["pointing"]).astype(str) == source]
            rows = rows.copy()
            rows["pointing"] = np.full(len(rows), label)
            truth_rows.append(rows)
    manifest = {"name": f"Synthetic survey: {n_pointings} pointings reusing the {len(pointings)} pointings of "
                        f"{dataset.name!r}",
                "simulated": bool(dataset.simulated),
                "description": (f"{n_pointings} pointings made by ksbcore simulate --survey from {base_dir} "
                                f"(pointing k is its pointing ((k - 1) mod {len(pointings)}) + 1: same images, "
                                "catalogues and input shear; same star and model-PSF fields). For throughput, "
                                "not new shear information. " + dataset.description)}
    if truth_rows:
        manifest["truth"] = "truth/shear_truth.ecsv"
    manifest["fields"] = fields
    with ResultSet(out_dir, kind=_KIND, overwrite=overwrite, inputs=[base_dir]) as result_set:
        if truth_rows:
            result_set.write_table(vstack(truth_rows), "truth/shear_truth.ecsv")
        write_manifest(result_set.directory, manifest)
        result_set.files.append("dataset.toml")
    return Path(out_dir)
