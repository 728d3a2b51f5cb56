"""A WSGI server for ``capper-tune dashboard`` that never swallows Ctrl-C.

optuna-dashboard's ``run_server`` serves with the standard library's wsgiref (through
bottle). wsgiref's ``BaseHandler.run`` wraps the application call in a bare ``except:``
and turns whatever it catches into a logged traceback and a 500 response, so a Ctrl-C
that arrives while a request is being answered (the dashboard computing a plot for a big
study, say) is lost: the server keeps running and the user must press Ctrl-C again.

Here the handler's ``handle_error`` re-raises an exception that is not an ``Exception``
(``KeyboardInterrupt``, ``SystemExit``), and it leaves ``serve_forever`` like a Ctrl-C
between requests does. Requests are not logged line by line (bottle's quiet mode).
"""

from __future__ import annotations

import socket
import sys
from collections.abc import Callable
from typing import Any
from wsgiref.handlers import SimpleHandler
from wsgiref.simple_server import ServerHandler, WSGIRequestHandler, WSGIServer, make_server

__all__ = ["make_dashboard_server"]


class _Handler(ServerHandler):
    def handle_error(self) -> None:
        exc = sys.exc_info()[1]
        if exc is not None and not isinstance(exc, Exception):
            raise exc
        super().handle_error()

    def close(self) -> None:
        if self.status is None:  # interrupted before a response: nothing to log
            SimpleHandler.close(self)
        else:
            super().close()


class _RequestHandler(WSGIRequestHandler):
    def handle(self) -> None:
        """``WSGIRequestHandler.handle`` with :class:`_Handler` in place of ``ServerHandler``."""
        self.raw_requestline = self.rfile.readline(65537)
        if len(self.raw_requestline) > 65536:
            self.requestline = ""
            self.request_version = ""
            self.command = ""
            self.send_error(414)
            return
        if not self.parse_request():
            return
        handler = _Handler(self.rfile, self.wfile, self.get_stderr(), self.get_environ(), multithread=False)
        handler.request_handler = self  # type: ignore[attr-defined]
        handler.run(self.server.get_app())  # type: ignore[attr-defined]

    def log_request(self, *args: Any, **kwargs: Any) -> None:
        pass


class _Server6(WSGIServer):
    address_family = socket.AF_INET6


def make_dashboard_server(app: Callable[..., Any], host: str, port: int) -> WSGIServer:
    """A single-threaded WSGI server on ``host:port`` (IPv6 when ``host`` has a colon);
    call ``serve_forever()`` on it, and ``server_close()`` after."""
    cls = _Server6 if ":" in host else WSGIServer
    return make_server(host, port, app, server_class=cls, handler_class=_RequestHandler)
