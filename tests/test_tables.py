"""ksbcore.tables.stack: the table astropy's vstack gives, faster when the tables agree."""

import numpy as np
import pytest
from astropy import units as u
from astropy.table import MaskedColumn, Table, vstack

from ksbcore.tables import stack


def _table(rng, n, **meta):
    t = Table({"x": rng.normal(size=n), "flags": rng.integers(0, 4, n), "name": np.full(n, "ab"),
               "v": rng.normal(size=(n, 2))}, meta=meta)
    t["x"].unit = u.pix
    t["x"].description = "position"
    t["flags"].format = "d"
    return t


def _assert_same(got, want):
    assert got.colnames == want.colnames
    assert got.meta == want.meta
    assert type(got) is type(want) and got.masked == want.masked
    for name in want.colnames:
        a, b = got[name], want[name]
        assert (a.dtype, a.shape, a.unit, a.description, a.format) == (b.dtype, b.shape, b.unit, b.description,
                                                                       b.format), name
        assert type(a) is type(b)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("ordered", [False, True])
def test_agreeing_tables_stack_as_vstack(ordered):
    rng = np.random.default_rng(1)
    tables = [_table(rng, n, k=1) for n in (3, 0, 5, 2)]
    order = rng.permutation(10) if ordered else None
    want = vstack(tables, metadata_conflicts="silent")
    got = stack(tables, order)
    _assert_same(got, want[order] if ordered else want)
    got["x"][0] = 99.0  # a new table: the inputs are untouched
    assert not np.any(np.concatenate([np.asarray(t["x"]) for t in tables]) == 99.0)


def test_disagreeing_tables_go_to_vstack():
    rng = np.random.default_rng(2)
    base = [_table(rng, 3, k=1), _table(rng, 4, k=1)]
    other_meta = [base[0], _table(rng, 2, k=2, extra="yes")]
    other_unit = [base[0], _table(rng, 2, k=1)]
    other_unit[1]["x"].unit = u.deg
    longer_string = [base[0], _table(rng, 2, k=1)]
    longer_string[1]["name"] = np.array(["abcdef"] * 2)
    missing = [base[0], _table(rng, 2, k=1)]
    missing[1].remove_column("v")
    masked = [base[0], _table(rng, 2, k=1)]
    masked[1]["x"] = MaskedColumn([1.0, 2.0], mask=[True, False], unit=u.pix, description="position")
    for case in (other_meta, other_unit, longer_string, missing, masked):
        _assert_same(stack(case), vstack(case, metadata_conflicts="silent"))
    assert len(stack([])) == 0
