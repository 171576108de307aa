"""Text from data, paths and messages, made safe for the page.

A data set's name, its field names, manifest values quoted in an error
message, the ``--data`` path and values read from the URL are not ours: put
into a Markdown or HTML pane as they are, ``<img src=x onerror=...>`` would run
script in every visitor's browser, and ``*`` or ``[...](...)`` would change
what the text says.  :func:`literal` turns such a text into Markdown (or HTML)
source that shows it character for character.  Plot titles, legends, axis
labels, tooltips and widget options are drawn by BokehJS as text and need
nothing.
"""

#: Characters replaced by a numeric character reference: HTML's specials and
#: every ASCII character Markdown (with Panel's extensions: tables, math,
#: strikethrough) may read as markup.  A character reference is always shown
#: as the character itself, never parsed again, in Markdown and in HTML.
_SPECIAL = frozenset("&<>\"'`*_[](){}#+-.!|~$\\=:\n\r")


def literal(text):
    """Markdown (or HTML) source that shows ``text`` literally.

    Parameters
    ----------
    text : object
        Anything; ``str(text)`` is shown.

    Returns
    -------
    str
        ``text`` with each markup character written as ``&#N;``.

    Examples
    --------
    >>> literal("<img src=x onerror=alert(1)> *a*")
    '&#60;img src&#61;x onerror&#61;alert&#40;1&#41;&#62; &#42;a&#42;'
    """
    return "".join(f"&#{ord(c)};" if c in _SPECIAL else c for c in str(text))
