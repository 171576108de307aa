"""Stacking the pipeline's tables without astropy's general machinery.

The pipeline stacks tables of one kind -- the chips of a field, the pointings
of a data set, the star fields of a model -- whose columns agree in name,
type and unit.  ``astropy.table.vstack`` handles every case (missing columns,
masks, mixins, metadata conflicts) at about 100 us per column, which made
stacking a tenth of a re-run after a weight change.  :func:`stack` builds the
same table from one ``numpy.concatenate`` per column when the tables agree,
and hands anything else to ``vstack``.
"""

import copy

import numpy as np
from astropy.table import Column, Table, vstack

__all__ = ["stack"]


def _plain(table):
    return type(table) is Table and not table.masked and all(type(c) is Column for c in table.itercols())


def _same_columns(tables):
    first = tables[0]
    names = first.colnames
    for t in tables[1:]:
        if t.colnames != names:
            return False
        for name in names:
            a, b = first[name], t[name]
            if (a.dtype != b.dtype or a.shape[1:] != b.shape[1:] or a.unit != b.unit
                    or a.description != b.description or a.format != b.format or a.meta != b.meta):
                return False
    return True


def stack(tables, order=None):
    """The rows of ``tables`` one after the other, as
    ``astropy.table.vstack(tables, metadata_conflicts="silent")`` gives them
    (optionally reordered: row ``i`` of the result is row ``order[i]`` of the
    stack).

    Parameters
    ----------
    tables : sequence of Table
    order : (N,) int array, optional
        A permutation of the stacked rows.

    Returns
    -------
    Table
        Same column names, dtypes, units, descriptions, formats and table
        meta as ``vstack``; when the tables' columns differ in any of these
        (or are masked or mixins), ``vstack`` itself builds it.
    """
    tables = list(tables)
    if not tables:
        return Table()
    if not (all(_plain(t) for t in tables) and _same_columns(tables)
            and all(t.meta == tables[0].meta for t in tables[1:])):
        out = vstack(tables, metadata_conflicts="silent")
        return out if order is None else out[order]
    columns = []
    for name in tables[0].colnames:
        ref = tables[0][name]
        data = np.concatenate([np.asarray(t[name]) for t in tables])
        if order is not None:
            data = data[order]
        columns.append(Column(data, name=name, unit=ref.unit, description=ref.description, format=ref.format,
                              meta=copy.deepcopy(ref.meta), copy=False))
    return Table(columns, meta=copy.deepcopy(tables[0].meta), copy=False)
