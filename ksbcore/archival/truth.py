"""Scoring a prepared data set against a simulation's truth.

For :func:`ksbcore.simulate.archival.make_archival_exposures` output: every
input object is in ``truth/objects.ecsv``.  Detections are matched to the
input that dominates their light (the brightest within
:data:`MATCH_RADIUS_PX`), as the sample data's catalogues are
(:func:`ksbcore.simulate.fields.match_detections`, 2.5 px: the 2 px used
before counted as missed galaxies of I ~ 24 whose barycentre at low S/N
was 2-2.5 px from the input, 9 of the 1281 scored).  Used by the tests and ``benchmarks/archival.py``.
"""

import numpy as np
from astropy.table import Table

from .. import flags as F
from ..io import load_dataset, read_catalogue
from ..wfpc2 import VIGNETTED_EDGE_PX
from .prepare import REJECT_BITS

__all__ = ["match_to_truth", "selection_scores", "selection_losses", "loss_table_lines", "LOSS_CAUSES",
           "MATCH_RADIUS_PX", "SATURATED_CLEAR_PX"]

#: Largest detection-input distance of a match, px: that of
#: :func:`ksbcore.simulate.fields.match_detections`, which made the sample
#: data's curated catalogues, so both are scored alike.
MATCH_RADIUS_PX = 2.5
#: Bits that mean "not used" for a galaxy, apart from being a star.
_GALAXY_REJECT = REJECT_BITS & ~F.CLASSIFIED_STAR
#: Rows and columns at the chip edge that ``ksbcore prepare`` masks (:func:`.masks.chip_mask`).
EDGE_STRIP_PX = 3


def match_to_truth(x, y, truth, radius=MATCH_RADIUS_PX):
    """Row of ``truth`` (columns ``x, y, mag``) matched to each position, -1 if none.

    The brightest input within ``radius`` px of the position (default
    :data:`MATCH_RADIUS_PX`).
    """
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.size == 0 or len(truth) == 0:
        return np.full(x.size, -1)
    d = np.hypot(x[:, None] - np.asarray(truth["x"], float)[None, :], y[:, None] - np.asarray(truth["y"], float)[None, :])
    near = d < radius
    mag = np.where(near, np.asarray(truth["mag"], float)[None, :], np.inf)
    return np.where(near.any(axis=1), np.argmin(mag, axis=1), -1)


#: Distance from a saturated star beyond which its masks (halo, bleed
#: columns, spikes) rarely reach a galaxy's stamp, px: ``completeness_clear``.
SATURATED_CLEAR_PX = 50.0


def selection_scores(simulation, prepared, stars_table=None, dprime_min=1.0, mag_max=25.0, margin_px=20,
                     curated=None, saturated_clear_px=SATURATED_CLEAR_PX):
    """Completeness and purity of the star and galaxy selection.

    Parameters
    ----------
    simulation : path
        Directory written by ``ksbcore simulate --archival``.
    prepared : path
        The data set ``ksbcore prepare`` made from it.
    stars_table : Table, optional
        The run's ``stars.fits`` (``field, chip, x, y, selected``): the purity
        of the stars the PSF model used.  Without it, of every star in the
        star fields' catalogues without a rejection flag.
    dprime_min, mag_max : float
        The galaxies scored for completeness: true ``d'`` above ``dprime_min``
        (noiseless, omega = 2 px) and input magnitude brighter than ``mag_max``.
    margin_px : int
        Of those, only galaxies at least this far from the chip edge and
        outside the vignetted strip (``completeness_unmasked``), as well as all
        of them (``completeness_all``).
    curated : Table, optional
        The sample data's ``truth/galaxies.ecsv`` (same scenes: ``pointing,
        chip, x, y, in_catalogue``): ``completeness_vs_curated`` is then the
        fraction kept of the scored, unmasked galaxies that the curated
        catalogue (one 2800 s image, sep) has.  With an ``area`` column (its
        catalogue's detection area, px^2), ``completeness_measurable`` is that
        of the scored, unmasked galaxies whose RRG stamp (``5 omega`` with
        ``omega = max(2, sqrt(area / pi))``, 2 px for those not in it) and
        the ``CHIP_EDGE`` strip fit on the chip: ``ksbcore run`` cannot
        measure the others from any catalogue.

    saturated_clear_px : float
        ``completeness_clear`` is that of the scored, unmasked galaxies
        farther than this from every saturated input star (a diagnostic: how
        much of the loss the simulated field's saturated stars make).

    Returns
    -------
    dict
        ``psf_star_purity`` (fraction of PSF stars that are true stars),
        ``n_psf_stars``; ``completeness_unmasked``, ``completeness_all``,
        ``n_galaxies_scored``; ``detected_unmasked`` (of the scored unmasked
        galaxies, those any detection matches, kept or not: the detection's
        share of the losses); ``completeness_clear``, ``n_clear`` (see
        ``saturated_clear_px``); ``galaxy_purity`` (kept galaxies that are true
        galaxies), ``n_galaxies_kept``.
    """
    truth = read_catalogue(f"{simulation}/truth/objects.ecsv", required=("x", "y", "chip", "target", "kind"))
    ds = load_dataset(prepared)
    out = {"n_psf_stars": 0, "psf_true": 0, "scored": 0, "found": 0, "scored_unmasked": 0, "found_unmasked": 0,
           "kept": 0, "kept_true": 0}
    for spec in ds.fields:
        det = read_catalogue(ds.path / spec.meta["detections"], required=("x", "y", "chip", "kind", "flags"))
        tf = truth[np.asarray(truth["target"]).astype(str) == spec.name]
        for chip in sorted(set(np.asarray(det["chip"]).tolist())):
            dc, tc = det[np.asarray(det["chip"]) == chip], tf[np.asarray(tf["chip"]) == chip]
            kind_true = np.asarray(tc["kind"]).astype(str)
            if spec.kind == "stars":
                if stars_table is not None:
                    s = stars_table[(np.asarray(stars_table["field"]).astype(str) == spec.name)
                                    & (np.asarray(stars_table["chip"]) == chip) & np.asarray(stars_table["selected"], bool)]
                    sx, sy = np.asarray(s["x_input"] if "x_input" in s.colnames else s["x"]), \
                        np.asarray(s["y_input"] if "y_input" in s.colnames else s["y"])
                else:
                    s = dc[(np.asarray(dc["kind"]).astype(str) == "star")
                           & ((np.asarray(dc["flags"]) & _GALAXY_REJECT) == 0)]
                    sx, sy = np.asarray(s["x"]), np.asarray(s["y"])
                idx = match_to_truth(sx, sy, tc)
                out["n_psf_stars"] += idx.size
                out["psf_true"] += int(np.sum((idx >= 0) & (kind_true[np.maximum(idx, 0)] == "star")))
                continue
            kept = dc[(np.asarray(dc["kind"]).astype(str) == "galaxy") & ((np.asarray(dc["flags"]) & _GALAXY_REJECT) == 0)]
            idx = match_to_truth(kept["x"], kept["y"], tc)
            out["kept"] += idx.size
            out["kept_true"] += int(np.sum((idx >= 0) & (kind_true[np.maximum(idx, 0)] == "galaxy")))
            found = np.zeros(len(tc), bool)
            found[idx[idx >= 0]] = True
            detected = np.zeros(len(tc), bool)  # by any detection, whatever its class and flags
            any_idx = match_to_truth(dc["x"], dc["y"], tc)
            detected[any_idx[any_idx >= 0]] = True
            with np.errstate(invalid="ignore"):
                scored = (kind_true == "galaxy") & (np.asarray(tc["dprime_true"], float) > dprime_min) \
                    & (np.asarray(tc["mag"], float) < mag_max)
            x, y = np.asarray(tc["x"], float), np.asarray(tc["y"], float)
            ny = nx = 800
            images = spec.read_images()
            if chip in images:
                ny, nx = images[chip].data.shape
            inner = (x >= max(VIGNETTED_EDGE_PX, margin_px)) & (y >= max(VIGNETTED_EDGE_PX, margin_px)) \
                & (x < nx - margin_px) & (y < ny - margin_px)
            clear = np.ones(x.size, bool)
            if "saturated" in tc.colnames:
                sat = np.asarray(tc["saturated"], bool) & (kind_true == "star")
                for sx, sy in zip(x[sat], y[sat]):
                    clear &= np.hypot(x - sx, y - sy) > saturated_clear_px
            out["clear"] = out.get("clear", 0) + int((scored & inner & clear).sum())
            out["clear_found"] = out.get("clear_found", 0) + int((scored & inner & clear & found).sum())
            out["scored"] += int(scored.sum())
            out["found"] += int((scored & found).sum())
            out["scored_unmasked"] += int((scored & inner).sum())
            out["found_unmasked"] += int((scored & inner & found).sum())
            out["detected_unmasked"] = out.get("detected_unmasked", 0) + int((scored & inner & detected).sum())
            if curated is not None:
                pointing = spec.name.split("-")[-1]
                cur = curated[(np.asarray(curated["pointing"]).astype(str) == pointing)
                              & (np.asarray(curated["chip"]) == chip) & np.asarray(curated["in_catalogue"], bool)]
                d = np.hypot(x[:, None] - np.asarray(cur["x"], float)[None, :],
                             y[:, None] - np.asarray(cur["y"], float)[None, :]) if len(cur) else np.full((x.size, 1), 9.0)
                in_curated = d.min(axis=1) < 1e-3
                if "area" in cur.colnames and len(cur):
                    # the RRG stamp (5 omega, omega = max(2, sqrt(A / pi)) with the curated catalogue's A)
                    # inside the chip and its CHIP_EDGE strip: ksbcore run cannot measure it otherwise
                    omega = np.where(in_curated, np.maximum(2.0, np.sqrt(np.asarray(cur["area"], float)[
                        np.argmin(d, axis=1)] / np.pi)), 2.0)
                    half = np.ceil(5.0 * omega) + EDGE_STRIP_PX
                    fits_chip = (x - half >= 0) & (y - half >= 0) & (x + half <= nx - 1) & (y + half <= ny - 1)
                    out["measurable"] = out.get("measurable", 0) + int((scored & inner & fits_chip).sum())
                    out["measurable_found"] = out.get("measurable_found", 0) + int(
                        (scored & inner & fits_chip & found).sum())
                out["curated"] = out.get("curated", 0) + int((scored & inner & in_curated).sum())
                out["curated_found"] = out.get("curated_found", 0) + int((scored & inner & in_curated & found).sum())
    ratio = lambda a, b: a / b if b else float("nan")  # noqa: E731
    return {"psf_star_purity": ratio(out["psf_true"], out["n_psf_stars"]), "n_psf_stars": out["n_psf_stars"],
            "completeness_unmasked": ratio(out["found_unmasked"], out["scored_unmasked"]),
            "completeness_all": ratio(out["found"], out["scored"]), "n_galaxies_scored": out["scored_unmasked"],
            "detected_unmasked": ratio(out.get("detected_unmasked", 0), out["scored_unmasked"]),
            "galaxy_purity": ratio(out["kept_true"], out["kept"]), "n_galaxies_kept": out["kept"],
            "completeness_vs_curated": ratio(out.get("curated_found", 0), out.get("curated", 0)),
            "n_curated_scored": out.get("curated", 0),
            "completeness_measurable": ratio(out.get("measurable_found", 0), out.get("measurable", 0)),
            "n_measurable": out.get("measurable", 0),
            "completeness_clear": ratio(out.get("clear_found", 0), out.get("clear", 0)), "n_clear": out.get("clear", 0)}


#: Why a scored galaxy is not in the galaxy catalogue, in the order a
#: detection's reasons are attributed (its first reason is its cause), then
#: the reasons without a detection of its own.
LOSS_CAUSES = (
    ("kept", None),
    ("classified a star", None),
    ("classified an artefact", None),
    ("stamp crosses the chip edge (CHIP_EDGE)", F.CHIP_EDGE),
    ("vignetted strip (VIGNETTED)", F.VIGNETTED),
    ("bad pixel in the core (DQ_BAD_PIXEL)", F.DQ_BAD_PIXEL),
    ("saturated-star halo, bleed column, spikes", F.SATURATED | F.NEAR_SATURATED_STAR | F.BLEED_COLUMN
     | F.DIFFRACTION_SPIKE),
    ("cosmic ray at the core (COSMIC_RAY)", F.COSMIC_RAY),
    ("fainter than the magnitude limit (FAINT)", F.FAINT),
    ("blended: inside a neighbour's detection (deblending)", None),
    ("detected 2.5-5 px away (matching)", None),
    ("not detected", None),
)


def selection_losses(simulation, prepared, dprime_min=1.0, mag_max=25.0, margin_px=20):
    """Where the scored galaxies of :func:`selection_scores` (the
    ``completeness_unmasked`` sample) are lost, one cause each.

    A galaxy matched by a detection (:func:`match_to_truth`) is kept, or lost
    to the first of :data:`LOSS_CAUSES` its detection carries; one that no
    detection matches is "blended" when it lies within 3 isophotal radii
    (sep's ``a, b, theta``) of a detection matched to another input, "detected
    2.5-5 px away" when an unmatched detection is that close, else "not
    detected".

    Returns
    -------
    dict
        ``n`` (scored galaxies), ``first`` (cause -> galaxies), ``alone``
        (cause -> galaxies lost to that cause only: what removing it alone
        would gain), ``galaxies`` (a Table, one row per scored galaxy:
        ``field, chip, x, y, mag, dprime_true, cause, det_id``, the id of
        the detection matched to it or -1).
    """
    truth = read_catalogue(f"{simulation}/truth/objects.ecsv", required=("x", "y", "chip", "target", "kind"))
    ds = load_dataset(prepared)
    first = {name: 0 for name, _ in LOSS_CAUSES}
    alone = {name: 0 for name, _ in LOSS_CAUSES}
    n = 0
    rows = []
    for spec in ds.fields:
        if spec.kind != "galaxies":
            continue
        det = read_catalogue(ds.path / spec.meta["detections"], required=("x", "y", "chip", "kind", "flags"))
        tf = truth[np.asarray(truth["target"]).astype(str) == spec.name]
        images = spec.read_images()
        for chip in sorted(set(np.asarray(det["chip"]).tolist())):
            dc, tc = det[np.asarray(det["chip"]) == chip], tf[np.asarray(tf["chip"]) == chip]
            ny, nx = images[chip].data.shape if chip in images else (800, 800)
            x, y = np.asarray(tc["x"], float), np.asarray(tc["y"], float)
            with np.errstate(invalid="ignore"):
                scored = (np.asarray(tc["kind"]).astype(str) == "galaxy") \
                    & (np.asarray(tc["dprime_true"], float) > dprime_min) & (np.asarray(tc["mag"], float) < mag_max) \
                    & (x >= max(VIGNETTED_EDGE_PX, margin_px)) & (y >= max(VIGNETTED_EDGE_PX, margin_px)) \
                    & (x < nx - margin_px) & (y < ny - margin_px)
            kind = np.asarray(dc["kind"]).astype(str)
            flags = np.asarray(dc["flags"], np.int64)
            kept = (kind == "galaxy") & ((flags & _GALAXY_REJECT) == 0)
            idx = match_to_truth(dc["x"], dc["y"], tc)
            dx, dy = np.asarray(dc["x"], float), np.asarray(dc["y"], float)
            ids = np.asarray(dc["id"]) if "id" in dc.colnames else np.arange(len(dc))
            for i in np.flatnonzero(scored):
                n += 1
                owned = np.flatnonzero(idx == i)
                cause, det_id = None, -1
                if owned.size and kept[owned].any():
                    cause, det_id = "kept", ids[owned[kept[owned]][0]]
                elif owned.size:
                    k = owned[np.argmax(np.asarray(dc["flux"], float)[owned])] if "flux" in dc.colnames else owned[0]
                    det_id = ids[k]
                    causes = [name for name, bit in LOSS_CAUSES[1:9]
                              if (name == "classified a star" and kind[k] == "star")
                              or (name == "classified an artefact" and kind[k] == "artefact")
                              or (bit is not None and flags[k] & bit)]
                    if causes:
                        cause = causes[0]
                        if len(causes) == 1:
                            alone[cause] += 1
                else:
                    cause = _undetected_cause(x[i], y[i], dx, dy, dc, idx)
                if cause is not None:
                    first[cause] += 1
                rows.append((spec.name, int(chip), x[i], y[i], float(tc["mag"][i]), float(tc["dprime_true"][i]),
                             cause or "kept by no reason (unflagged, not a galaxy)", int(det_id)))
    galaxies = Table(rows=rows or None, names=("field", "chip", "x", "y", "mag", "dprime_true", "cause", "det_id"),
                     dtype=("<U32", int, float, float, float, float, "<U64", np.int64))
    return {"n": n, "first": first, "alone": alone, "galaxies": galaxies}


def _undetected_cause(x, y, dx, dy, dc, idx):
    ux, uy = x - dx, y - dy
    d = np.hypot(ux, uy)
    if d.size and d.min() < 5.0 and idx[np.argmin(d)] < 0:
        return "detected 2.5-5 px away (matching)"
    if d.size and {"a", "b", "theta"} <= set(dc.colnames):
        c, s = np.cos(np.asarray(dc["theta"], float)), np.sin(np.asarray(dc["theta"], float))
        r2 = ((ux * c + uy * s) / np.asarray(dc["a"], float)) ** 2 \
            + ((-ux * s + uy * c) / np.asarray(dc["b"], float)) ** 2
        if np.any(r2 < 9.0):
            return "blended: inside a neighbour's detection (deblending)"
    return "not detected"


def loss_table_lines(losses):
    """The loss table of :func:`selection_losses` as text lines."""
    n = losses["n"]
    lines = [f"  {'of ' + str(n) + ' scored galaxies':58s} {'first':>6s} {'share':>6s} {'alone':>6s}"]
    for name, _ in LOSS_CAUSES:
        count = losses["first"][name]
        if count or name == "kept":
            share = count / n if n else float("nan")
            lone = "" if name == "kept" or name in _UNDETECTED else str(losses["alone"][name])
            lines.append(f"  {name:58s} {count:6d} {share:6.3f} {lone:>6s}")
    return lines


_UNDETECTED = {"blended: inside a neighbour's detection (deblending)", "detected 2.5-5 px away (matching)",
               "not detected"}
