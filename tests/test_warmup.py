"""The server's warm-up (dashboard.warmup): after it, a first visit's data are in the
process-wide caches the sessions read, made once; a tab that cannot be made is skipped
and said in the log, not raised; a pipeline is warmed once."""

import logging

from dashboard import data, tabs, views, warmup
from dashboard.state import DashboardState
from dashboard.tabs import psf_qa, teaching, validity
from dashboard.tabs.base import Tab
from ksbcore import validity as simulation
from ksbcore.errors import DataError


def test_warm_fills_what_a_first_visit_reads(tiny_dataset):
    pipeline = data.get_pipeline(tiny_dataset)
    state = DashboardState.for_dataset(pipeline.dataset)
    seconds = warmup.warm(pipeline, state)
    assert set(seconds) >= {"psf_qa", "validity", "teaching"}
    result = views.LazyResult(pipeline, state.to_params())
    # each tab's own data: asking again is a cache hit, not a computation
    for cache, ask in ((views._ORDER_SCANS, lambda: psf_qa.order_scan_of(result)),
                       (simulation._TABLES, lambda: validity.warm(result, state)),
                       (teaching._WHAT_IFS, lambda: teaching.warm(result, state))):
        misses = cache.misses
        ask()
        assert cache.misses == misses, cache
    # the pipeline's pieces too: from its cache, not recomputed
    misses = sum(cache.misses for cache in pipeline._caches.values())
    for tab in tabs.TABS:
        for attribute in tabs.pieces_of(tab.name).values():
            getattr(views.LazyResult(pipeline, state.to_params()), attribute)
    assert sum(cache.misses for cache in pipeline._caches.values()) == misses


def test_a_tab_that_cannot_be_made_is_skipped_and_logged(tiny_dataset, caplog, monkeypatch):
    def cannot(result, state):
        raise DataError("no stars for this fit")
    broken = Tab(name="broken", title="Broken", build=lambda context: None, warm=cannot)
    monkeypatch.setattr(warmup.tabs, "TABS", (broken, *tabs.TABS))
    pipeline = data.get_pipeline(tiny_dataset)
    with caplog.at_level(logging.INFO, logger="dashboard.warmup"):
        seconds = warmup.warm(pipeline, DashboardState.for_dataset(pipeline.dataset))
    assert set(seconds) == {"broken", *(t.name for t in tabs.TABS)}  # it went on after the failure
    assert any("warm-up of the broken tab skipped: no stars for this fit" in r.getMessage()
               for r in caplog.records), caplog.text


def test_a_pipeline_is_warmed_once(tiny_dataset):
    pipeline = data.get_pipeline(tiny_dataset)
    state = DashboardState.for_dataset(pipeline.dataset)
    warmup._STARTED.discard(pipeline)
    thread = warmup.start(pipeline, state)
    assert thread is not None and warmup.start(pipeline, state) is None
    thread.join(timeout=600)
    assert not thread.is_alive()
