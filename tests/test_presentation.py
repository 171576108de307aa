"""Presentation mode's figure styling (dashboard.presentation) without a browser: the
fonts it sets, what it sets back, and the title wrapping that keeps large titles whole."""

import pytest
from bokeh.document import Document
from bokeh.plotting import figure

from dashboard import presentation
from dashboard.presentation import FIGURE_FONTS


def test_wrapped_lines_fit_and_keep_every_word():
    text = "Camera distortion e^φ = 2γ, per chip (fig:wf_shear)"
    lines = presentation.wrapped(text, 15, 430).split("\n")
    per_line = int(430 / (presentation._CHAR_EM * 15 * 4 / 3))
    assert len(lines) == 2 and all(len(line) <= per_line for line in lines), lines
    assert " ".join(lines) == text
    assert presentation.wrapped(text, 15, 2000) == text  # fits: one line
    assert presentation.wrapped("averyveryverylongword", 15, 20) == "averyveryverylongword"


def _figure():
    fig = figure(title="A title long enough to need two lines at the large size", width=300, height=300)
    fig.line([0, 1], [0, 1], legend_label="curve")
    fig.xaxis.axis_label = "x (px)"
    fig.yaxis.major_label_text_font_size = "9pt"  # set explicitly: must come back as 9pt
    return fig


def test_large_fonts_on_and_back():
    fig = _figure()
    before = {"title": fig.title.text, "x_label": fig.xaxis[0].axis_label_text_font_size,
              "legend": fig.legend[0].label_text_font_size}
    presentation.style_figure(fig, True)
    assert fig.title.text_font_size == FIGURE_FONTS["title"]
    assert fig.xaxis[0].axis_label_text_font_size == FIGURE_FONTS["axis_label"]
    assert fig.yaxis[0].major_label_text_font_size == FIGURE_FONTS["major_label"]
    assert fig.legend[0].label_text_font_size == FIGURE_FONTS["legend"]
    assert "\n" in fig.title.text and fig.title.text.replace("\n", " ") == before["title"]
    presentation.style_figure(fig, True)  # again (a HoloViews update calls it each time): no change
    assert fig.title.text.replace("\n", " ") == before["title"]
    presentation.style_figure(fig, False)
    assert fig.title.text == before["title"]
    assert fig.xaxis[0].axis_label_text_font_size == before["x_label"]
    assert fig.yaxis[0].major_label_text_font_size == "9pt"
    assert fig.legend[0].label_text_font_size == before["legend"]


def test_a_new_title_set_while_large_is_the_one_restored():
    fig = _figure()
    presentation.style_figure(fig, True)
    fig.title.text = "A new title from an update"  # what HoloViews does on an update
    presentation.style_figure(fig, True)
    presentation.style_figure(fig, False)
    assert fig.title.text == "A new title from an update"


@pytest.mark.parametrize("large", [True, False])
def test_documents_are_marked_one_by_one(large):
    doc, other = Document(), Document()
    presentation.set_document(doc, large)
    assert presentation.is_large(doc) is large
    assert not presentation.is_large(other)
    presentation.set_document(doc, False)
    assert not presentation.is_large(doc)


def _fits(text, size_pt, width_px):
    per_line = int(width_px / (presentation._CHAR_EM * size_pt * 4 / 3))
    return all(len(line) <= per_line for line in text.split("\n"))


def test_set_title_breaks_a_long_title_to_fit_at_either_size():
    # a star field's whisker title at the page's size was cut off at the figure's edge (Bokeh
    # titles do not wrap): a figure titled through set_title gets it in lines that fit, normal
    # or large, and back
    fig = figure(frame_width=430, frame_height=430)
    text = "fig:ngc6572: stars NGC6572 (raw, weighted with ω*; grey: all stars)"
    presentation.set_title(fig, text)
    normal = fig.title.text
    assert normal.count("\n") == 1 and normal.replace("\n", " ") == text
    assert _fits(normal, presentation.NORMAL_TITLE_PT, 430)
    presentation.style_figure(fig, True)
    large = fig.title.text
    assert large != normal and large.replace("\n", " ") == text
    assert _fits(large, float(FIGURE_FONTS["title"].rstrip("pt")), 430)
    presentation.style_figure(fig, False)
    assert fig.title.text == normal
    presentation.set_title(fig, "short")
    assert fig.title.text == "short"


def test_a_figure_titled_in_presentation_mode_gets_the_large_fonts():
    doc = Document()
    presentation.set_document(doc, True)
    fig = figure(frame_width=430, frame_height=430)
    doc.add_root(fig)
    presentation.set_title(fig, "The story's next step")
    assert fig.title.text_font_size == FIGURE_FONTS["title"]
    assert fig.xaxis[0].axis_label_text_font_size == FIGURE_FONTS["axis_label"]
    presentation.set_document(doc, False)
