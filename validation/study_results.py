"""One results file per validation study: ``validation/results/<study>.ecsv``.

Each script of ``validation/`` (accuracy studies: what the chain recovers,
against closed forms, GalSim or the paper) prints its figures and writes them
with :func:`write` as one ECSV table, with the command line, the ksbcore
version and the date in its metadata.  Docstrings that quote an accuracy
point to that file instead of carrying the numbers in prose.  Timings live in
``benchmarks/``.
"""

import datetime
import sys
from pathlib import Path

from astropy.table import Table

import ksbcore
from ksbcore.io import write_table

RESULTS = Path(__file__).resolve().parent / "results"


def write(study, table, **meta):
    """Write ``table`` (a Table, a dict of columns or a list of row dicts) as ``results/<study>.ecsv``
    (replacing the previous run's) and return its path."""
    table = table if isinstance(table, Table) else Table(table) if isinstance(table, dict) else Table(rows=table)
    table.meta.update(meta)
    table.meta.update(study=study, command=" ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
                      ksbcore_version=ksbcore.__version__,
                      date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / f"{study}.ecsv"
    write_table(table, path, overwrite=True)
    print(f"results written to {path}")
    return path
