"""dashboard.viewer.batched_model_walks: Bokeh's walk of the model graph after a batch of plot
updates runs once, and only when an update changed the graph (a cheap control change
replaces data only)."""

from bokeh.document import Document
from bokeh.models import ColumnDataSource
from bokeh.plotting import figure

from dashboard.viewer import batched_model_walks


def _document():
    doc = Document()
    fig = figure()
    source = ColumnDataSource({"x": [0.0, 1.0], "y": [0.0, 1.0]})
    fig.scatter("x", "y", source=source)
    doc.add_root(fig)
    walks = []
    recompute = doc.models.recompute
    doc.models.recompute = lambda: (walks.append(1), recompute())
    return doc, fig, source, walks


def test_new_data_only_needs_no_walk():
    doc, _, source, walks = _document()
    with batched_model_walks(doc):
        source.data = {"x": [2.0, 3.0], "y": [1.0, 0.0]}
        source.data = {"x": [4.0], "y": [5.0]}
    assert walks == []
    with doc.models.freeze():  # Bokeh's own: a walk whatever changed
        source.data = {"x": [2.0], "y": [1.0]}
    assert walks == [1]


def test_new_models_are_found_once_at_the_end():
    doc, fig, _, walks = _document()
    with batched_model_walks(doc):
        first = fig.line([0, 1], [1, 0])
        second = fig.line([0, 1], [0, 1])
        assert walks == [] and doc.get_model_by_id(first.id) is None  # deferred
    assert walks == [1]
    assert doc.get_model_by_id(first.id) is first and doc.get_model_by_id(second.id) is second


def test_an_inner_batch_leaves_the_walk_to_the_outer_one():
    doc, fig, _, walks = _document()
    with batched_model_walks(doc):
        with batched_model_walks(doc):
            line = fig.line([0, 1], [1, 0])
        assert walks == []
    assert walks == [1] and doc.get_model_by_id(line.id) is line
    assert "invalidate" not in vars(doc.models)  # Bokeh's own method again


def test_no_document_is_no_batch():
    with batched_model_walks(None):
        pass
