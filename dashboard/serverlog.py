"""A clean server log: messages to a page that is gone are not errors.

When a visitor closes a page while the server is still sending it an update,
Tornado's write to the closed socket fails with ``WebSocketClosedError``.
Panel starts those writes as tasks and, when it destroys the closed
session's document, cancels them; one already failed is not awaited by
anyone, and asyncio logs "Task exception was never retrieved" with two
tracebacks: noise in the log of a server that did nothing wrong.
:func:`install` makes the event loop drop exactly those (a debug line
instead) and pass everything else to the handler it had.
"""

import asyncio
import logging

from tornado.iostream import StreamClosedError
from tornado.websocket import WebSocketClosedError

log = logging.getLogger(__name__)

#: Exceptions of a write to a socket whose page has been closed.
CLOSED = (WebSocketClosedError, StreamClosedError)


def closed_socket_handler(previous):
    """An asyncio exception handler that drops failed writes to closed pages.

    Parameters
    ----------
    previous : callable or None
        ``handler(loop, context)`` to pass every other context to (None: the
        loop's default handler).
    """
    def handler(loop, context):
        if isinstance(context.get("exception"), CLOSED):
            log.debug("a message to a closed page was dropped: %s", context.get("message"))
            return
        if previous is not None:
            previous(loop, context)
        else:
            loop.default_exception_handler(context)
    handler.drops_closed_sockets = True
    return handler


def install(loop=None):
    """Install :func:`closed_socket_handler` on ``loop`` (the running loop), once."""
    try:
        loop = loop or asyncio.get_running_loop()
    except RuntimeError:  # no loop runs (a script, a test): nothing to guard
        return None
    current = loop.get_exception_handler()
    if not getattr(current, "drops_closed_sockets", False):
        loop.set_exception_handler(closed_socket_handler(current))
    return loop
