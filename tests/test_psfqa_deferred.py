"""dashboard.deferred outside a server: a job runs only when asked (or when ``auto``), once per key
for every view of it, and a failure is a message that a later request retries."""

import itertools

from dashboard import deferred
from dashboard.deferred import Deferred
from ksbcore.errors import DataError

_keys = itertools.count()


def _counting(result=lambda n: n):
    calls = []

    def compute(x):
        calls.append(x)
        return result(x)
    return compute, calls


def test_a_job_runs_only_when_asked_and_once_per_key_for_every_session():
    key = ("test", next(_keys))
    compute, calls = _counting(lambda x: x * 2)
    first = Deferred(compute, lambda: (key, {"x": 21}))
    second = Deferred(compute, lambda: (key, {"x": 21}))
    first.show()
    assert (first.state, first.value, calls) == ("idle", None, [])  # not asked for: nothing runs
    first.start()
    assert (first.state, first.value, first.message, calls) == ("done", 42, "", [21])
    second.show()  # another session: the value at once, not computed again
    assert (second.state, second.value, calls) == ("done", 42, [21])
    assert deferred.job(key).result() == (42, "")


def test_auto_starts_a_new_key_and_a_settings_change_follows_the_new_key():
    settings = {"x": 1}
    compute, calls = _counting()
    view = Deferred(compute, lambda: (("test", next(_keys), settings["x"]), dict(settings)), auto=lambda: True)
    view.show()
    assert (view.state, view.value) == ("done", 1)
    settings["x"] = 2
    view.show()
    assert (view.state, view.value, calls) == ("done", 2, [1, 2])


def test_a_failure_is_a_message_and_asking_again_retries():
    key = ("test", next(_keys))
    outcomes = iter([DataError("no truth table"), 7])

    def compute():
        outcome = next(outcomes)
        if isinstance(outcome, Exception):
            raise outcome
        return outcome
    view = Deferred(compute, lambda: (key, {}))
    view.start()
    assert (view.state, view.value, view.message) == ("done", None, "no truth table")
    assert deferred.job(key) is None  # forgotten: the next request computes again
    view.start()
    assert (view.state, view.value, view.message) == ("done", 7, "")
