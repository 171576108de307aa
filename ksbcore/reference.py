"""Published values of Rhodes, Refregier & Groth (2000) to compare results with.

Only numbers printed in the paper are here, each with the paper's own label,
so that a benchmark or the dashboard can put a measured table beside the
paper's without anyone copying numbers by hand again.
"""

import math

from astropy.table import Table

#: tab:stats of the paper: (sample, corrections, <e1r>, err, <e2r>, err,
#: <e1>, err, <e2>, err, sigma_e).  Sample names follow
#: :func:`ksbcore.diagnostics.stats_table`; "model PSF" rows are the paper's
#: Tiny Tim rows; sigma_e is NaN where the paper prints none.
_TAB_STATS = (
    ("camera distortion", "", 0.007, 0.001, -0.000, 0.001, 0.000, 0.001, -0.000, 0.001, None),
    ("stars M4+NGC6572", "", -0.047, 0.001, 0.001, 0.001, -0.014, 0.001, -0.020, 0.002, None),
    ("stars M4+NGC6572", "d,a", -0.003, 0.001, 0.000, 0.001, -0.002, 0.001, 0.002, 0.001, None),
    ("stars M4", "", -0.040, 0.002, -0.001, 0.001, -0.010, 0.001, -0.020, 0.002, None),
    ("stars M4", "d,a", 0.004, 0.001, 0.000, 0.001, 0.003, 0.001, 0.003, 0.001, None),
    ("stars NGC6572", "", -0.053, 0.002, 0.003, 0.002, -0.019, 0.002, -0.020, 0.003, None),
    ("stars NGC6572", "d,a", -0.009, 0.001, -0.000, 0.001, -0.007, 0.001, 0.001, 0.001, None),
    ("model PSF -1.5um", "", -0.035, 0.003, -0.000, 0.003, -0.032, 0.002, -0.031, 0.003, None),
    ("model PSF +2.0um", "", -0.033, 0.003, -0.001, 0.002, -0.025, 0.001, -0.023, 0.003, None),
    ("model PSF -5.0um", "", -0.038, 0.004, -0.000, 0.003, -0.038, 0.002, -0.037, 0.004, None),
    ("small galaxies", "", -0.009, 0.004, -0.002, 0.004, 0.005, 0.004, -0.005, 0.004, 0.24),
    ("small galaxies", "d", -0.013, 0.004, -0.001, 0.004, 0.004, 0.004, -0.004, 0.004, 0.24),
    ("small galaxies", "d,a", 0.004, 0.004, 0.000, 0.004, 0.011, 0.004, 0.005, 0.004, 0.24),
    ("large galaxies", "", 0.004, 0.003, -0.000, 0.003, 0.006, 0.003, -0.005, 0.003, 0.24),
    ("large galaxies", "d", 0.001, 0.003, -0.000, 0.003, 0.007, 0.003, -0.006, 0.003, 0.24),
    ("large galaxies", "d,a", 0.005, 0.003, 0.000, 0.003, 0.009, 0.003, -0.003, 0.003, 0.24),
    ("large galaxies", "d,a,i", 0.008, 0.004, -0.000, 0.004, 0.009, 0.004, -0.001, 0.004, 0.31),
)

#: Columns of :func:`paper_stats`, as those of :data:`ksbcore.diagnostics.STATS_COLUMNS` without ``n``.
PAPER_STATS_COLUMNS = ("sample", "corrections", "e1r", "e1r_err", "e2r", "e2r_err", "e1", "e1_err",
                       "e2", "e2_err", "sigma_e")


def paper_stats():
    """tab:stats of the paper as a Table (columns :data:`PAPER_STATS_COLUMNS`).

    Ellipticities are dimensionless, chip-averaged over WF2-4 as in the paper;
    ``sigma_e`` is NaN for the rows where the paper gives none.

    >>> t = paper_stats()
    >>> str(t[0]["sample"]), float(t[0]["e1r"]), float(t[0]["e1r_err"])
    ('camera distortion', 0.007, 0.001)
    """
    rows = [row[:-1] + (float("nan") if row[-1] is None else row[-1],) for row in _TAB_STATS]
    table = Table(rows=rows, names=PAPER_STATS_COLUMNS, dtype=[str, str] + [float] * 9)
    table.meta["source"] = "Rhodes, Refregier & Groth (2000), ApJ 536, 79, tab:stats"
    return table


def find_stats_row(table, sample, corrections):
    """The row of ``table`` (``paper_stats()`` or a measured stats table) for
    ``sample`` and ``corrections``, or None if it has none."""
    for row in table:
        if row["sample"] == sample and (row["corrections"] or "") == corrections:
            return row
    return None


#: Columns of :func:`stats_beside_paper`.  The angle brackets are U+27E8/9:
#: tables that render names as HTML would take ``<e1r>`` for a tag.
BESIDE_PAPER_COLUMNS = ("sample", "corrections", "n", "⟨e1r⟩", "paper ⟨e1r⟩", "⟨e2r⟩", "paper ⟨e2r⟩",
                        "⟨e1⟩", "paper ⟨e1⟩", "⟨e2⟩", "paper ⟨e2⟩", "σ_e", "paper σ_e")


def stats_beside_paper(stats):
    """A measured tab:stats (:func:`ksbcore.diagnostics.stats_table`) with the
    paper's value beside each mean, as text for display.

    Returns
    -------
    list of dict
        One dict per row of ``stats``, keys :data:`BESIDE_PAPER_COLUMNS`:
        means as ``"+0.007 ± 0.001"`` (3 decimals), ``sigma_e`` with 2;
        ``"-"`` for a non-finite measured mean, blank where the paper has no
        such row or value.
    """
    paper = paper_stats()
    rows = []
    for row in stats:
        ref = find_stats_row(paper, row["sample"], row["corrections"] or "")
        out = {"sample": str(row["sample"]), "corrections": row["corrections"] or "-", "n": int(row["n"])}
        for c in ("e1r", "e2r", "e1", "e2"):
            out[f"⟨{c}⟩"] = f"{row[c]:+.3f} ± {row[c + '_err']:.3f}" if math.isfinite(row[c]) else "-"
            out[f"paper ⟨{c}⟩"] = f"{ref[c]:+.3f} ± {ref[c + '_err']:.3f}" if ref is not None else ""
        out["σ_e"] = f"{row['sigma_e']:.2f}" if math.isfinite(row["sigma_e"]) else ""
        out["paper σ_e"] = f"{ref['sigma_e']:.2f}" if ref is not None and math.isfinite(ref["sigma_e"]) else ""
        rows.append(out)
    return rows
