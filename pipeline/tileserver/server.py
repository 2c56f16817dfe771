"""The HTTP face of the embedded tile server: ``GET /{z}/{x}/{y}.png`` on 127.0.0.1, like any XYZ server.

The standard library's ``ThreadingHTTPServer`` is enough: tiles are served from the disk cache in well under
a millisecond, rendering happens in :class:`~.render.TileRenderer` (which serialises work per metatile), and
no dependency is added. HTTP/1.1 keep-alive lets the fetch stage's pooled session reuse connections.

A thread per connection must not let idle or hostile clients grow the process: a connection gets
``timeout_s`` to deliver each request's line and headers (in total, so trickling bytes does not help) and
for each read or write after it, and at most ``max_connections`` are served at once. One more takes the slot
of the connection idle the longest (none of its next request sent), so silent connections cannot keep
others out; if none is idle it is answered ``503`` with ``Retry-After``, which the tile client waits out and
retries. The rendered tiles' cache stops growing at ``max_cache_gib``. Socket errors (a client gone, a
full disk) are one line on stderr, never a traceback.
"""

from __future__ import annotations

import contextlib
import io
import re
import socket
import sys
import threading
import time
from collections.abc import Callable
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any
from urllib.parse import urlsplit

from pipeline.base.errors import TileServerError
from pipeline.tileserver.render import TileRenderer
from pipeline.tileserver.store import FeatureStore, build_store, default_cache_dir

if TYPE_CHECKING:
    from _typeshed import WriteableBuffer

DEFAULT_MAX_ZOOM = 20
HIGHEST_MAX_ZOOM = 22
"""carto's widths stop growing at z20; z21/z22 are allowed on request (finer pixels, same line widths)."""

DEFAULT_TIMEOUT_S = 10.0
"""Seconds a connection has for a request's head, and for each read or write after it (loopback clients
need milliseconds; an idle keep-alive connection is closed after it and reopened by the client's pool)."""
DEFAULT_MAX_CONNECTIONS = 64
"""Connections served at once, one thread each: well above the fetch stage's ``tiles.concurrency`` (8 by
default, shared by all workers) plus one pooled connection per worker."""
BUSY_RETRY_AFTER_S = 1
EVICTION_WAIT_S = 1.0
"""How long the accept loop waits for an evicted idle connection's thread to let go of its slot."""
DEFAULT_MAX_CACHE_GIB = 32.0
"""The rendered tiles' disk cache stops growing here (a z20 tile is ~5-280 kB; Liechtenstein's 7 688 maps
took 2.1 GB): past it, tiles are drawn for each request and not kept."""

_TILE_PATH = re.compile(r"/(\d{1,9})/(\d{1,9})/(\d{1,9})\.png")
_BUSY_BODY = b"too many connections, retry later\n"
_BUSY_REPLY = (
    f"HTTP/1.1 503 Service Unavailable\r\nRetry-After: {BUSY_RETRY_AFTER_S}\r\n"
    f"Content-Type: text/plain\r\nContent-Length: {len(_BUSY_BODY)}\r\nConnection: close\r\n\r\n"
).encode() + _BUSY_BODY
_CLIENT_GONE = (BrokenPipeError, ConnectionResetError, ConnectionAbortedError, TimeoutError)
"""Socket errors that only mean the client went away or stalled: nothing to report."""


class _TileHTTPServer(ThreadingHTTPServer):
    daemon_threads = True  # request threads never keep the process alive
    request_queue_size = 128

    def __init__(
        self,
        address: tuple[str, int],
        renderer: TileRenderer,
        max_zoom: int,
        verbose: bool,
        timeout_s: float,
        max_connections: int,
    ) -> None:
        self.renderer = renderer
        self.max_zoom = max_zoom
        self.verbose = verbose
        self.timeout_s = timeout_s
        self._slots = threading.BoundedSemaphore(max_connections)
        self._idle: dict[socket.socket, float] = {}  # connections awaiting their next request, since when
        self._idle_guard = threading.Lock()
        super().__init__(address, _TileHandler)

    def idle(self, connection: socket.socket, waiting: bool) -> None:
        """Note that ``connection`` awaits its next request (no byte of it yet), or no longer does."""
        with self._idle_guard:
            if waiting:
                self._idle.setdefault(connection, time.monotonic())
            else:
                self._idle.pop(connection, None)

    def _evict_idle(self) -> bool:
        """Close the connection idle the longest, so that a newcomer takes its slot: a client holding every
        slot with connections that send nothing cannot keep the others out. Whether one was closed."""
        with self._idle_guard:
            if not self._idle:
                return False
            oldest = min(self._idle, key=self._idle.__getitem__)
            del self._idle[oldest]
        with contextlib.suppress(OSError):
            oldest.shutdown(socket.SHUT_RDWR)  # its thread reads the end of the stream and lets go
        return True

    def process_request(self, request: Any, client_address: Any) -> None:
        """A thread for the connection if one of ``max_connections`` slots is free, or one that an idle
        connection gives up (:meth:`_evict_idle`, waited for at most :data:`EVICTION_WAIT_S`), else a 503
        and close (the accept loop never waits longer, so a flood cannot stall it or :meth:`shutdown`)."""
        free = self._slots.acquire(blocking=False)
        if not free and self._evict_idle():
            free = self._slots.acquire(timeout=EVICTION_WAIT_S)
        if not free:
            with contextlib.suppress(OSError):
                request.setblocking(False)  # never wait on this client: a fresh send buffer takes the reply
                with contextlib.suppress(BlockingIOError):
                    request.recv(65536)  # a request left unread would turn the close into a reset
                request.send(_BUSY_REPLY)
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self._slots.release()  # the thread never started
            raise

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._slots.release()

    def handle_error(self, request: Any, client_address: Any) -> None:
        """A socket error is one line (none when the client just went away); anything else is a bug, and
        keeps the standard traceback."""
        exc = sys.exception()
        if isinstance(exc, _CLIENT_GONE):
            return
        if isinstance(exc, OSError):
            self.log_fault(client_address, exc)
            return
        super().handle_error(request, client_address)

    def log_fault(self, client_address: tuple[str, int], exc: Exception) -> None:
        """One line on stderr for a fault of the server's own (a full disk, say), verbose or not."""
        sys.stderr.write(f"tileserver: request from {client_address[0]}:{client_address[1]} failed: {exc}\n")


class _HeadReader(io.RawIOBase):
    """The connection's reads; while a request's head is awaited (:attr:`deadline` set), a read waits only
    for what is left of it, so a client trickling a byte at a time cannot hold its thread forever."""

    def __init__(self, connection: socket.socket, on_data: Callable[[], None]) -> None:
        self._connection = connection
        self._on_data = on_data
        self.deadline: float | None = None

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: WriteableBuffer) -> int:
        if self.deadline is not None:
            left = self.deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("the request's line and headers did not arrive in time")
            self._connection.settimeout(left)
        count = self._connection.recv_into(buffer)
        if count:
            self._on_data()
        return count


class _TileHandler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    disable_nagle_algorithm = True  # headers and body go out as two writes; don't wait 40 ms between them
    server_version = "hmp-drl-tileserver/1"
    server: _TileHTTPServer

    def setup(self) -> None:
        super().setup()
        self.connection.settimeout(self.server.timeout_s)
        # Read through _HeadReader instead of the socket file setup() made (closing that file lets the
        # socket itself close when the connection ends).
        self.rfile.close()
        self._head_reader = _HeadReader(self.connection, lambda: self.server.idle(self.connection, False))
        self.rfile = io.BufferedReader(self._head_reader)

    def handle_one_request(self) -> None:
        self._head_reader.deadline = time.monotonic() + self.server.timeout_s
        self.server.idle(self.connection, True)  # until the first byte of the next request
        super().handle_one_request()

    def finish(self) -> None:
        self.server.idle(self.connection, False)
        super().finish()

    def parse_request(self) -> bool:
        self.server.idle(self.connection, False)  # its request line is here (perhaps buffered earlier)
        parsed = super().parse_request()  # the headers are read: back to timeout_s per read or write
        self._head_reader.deadline = None
        self.connection.settimeout(self.server.timeout_s)
        return parsed

    def do_GET(self) -> None:
        self._serve(send_body=True)

    def do_HEAD(self) -> None:
        self._serve(send_body=False)

    def _serve(self, send_body: bool) -> None:
        match = _TILE_PATH.fullmatch(urlsplit(self.path).path)
        if match is None:
            self._reply(HTTPStatus.BAD_REQUEST, b"expected /{z}/{x}/{y}.png\n", "text/plain", send_body)
            return
        z, x, y = (int(g) for g in match.groups())
        if z > self.server.max_zoom:
            message = f"zoom {z} is above this server's maximum zoom {self.server.max_zoom}\n"
            self._reply(HTTPStatus.NOT_FOUND, message.encode(), "text/plain", send_body)
            return
        if not (0 <= x < 2**z and 0 <= y < 2**z):
            message = f"tile {z}/{x}/{y} does not exist: x and y must lie in 0..{2**z - 1}\n"
            self._reply(HTTPStatus.NOT_FOUND, message.encode(), "text/plain", send_body)
            return
        try:
            data = self.server.renderer.tile(z, x, y)
        except (TileServerError, RuntimeError, OSError) as exc:
            if isinstance(exc, OSError):  # the server's own trouble (e.g. a full disk): say so once
                self.server.log_fault(self.client_address, exc)
            self._reply(HTTPStatus.INTERNAL_SERVER_ERROR, f"{exc}\n".encode(), "text/plain", send_body)
            return
        self._reply(HTTPStatus.OK, data, "image/png", send_body)

    def _reply(self, status: HTTPStatus, body: bytes, content_type: str, send_body: bool) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        if status is HTTPStatus.OK:
            self.send_header("Cache-Control", "public, max-age=86400")
        self.end_headers()
        if send_body:
            self.wfile.write(body)

    def log_message(self, format: str, *args: object) -> None:
        if self.server.verbose:
            sys.stderr.write(f"{self.address_string()} - {format % args}\n")


class EmbeddedTileServer:
    """Renders an OSM extract in carto colours and serves it over HTTP from a background thread.

    The thread is a daemon of the calling process, so the server dies with it. Use as a context manager,
    or call :meth:`start` and :meth:`stop`::

        with EmbeddedTileServer("city.osm.pbf") as server:
            fetch(server.url_template)  # "http://127.0.0.1:PORT/{z}/{x}/{y}.png"
    """

    def __init__(
        self,
        osm_path: str | Path,
        cache_dir: str | Path | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        max_zoom: int = DEFAULT_MAX_ZOOM,
        metatile: int = 8,
        verbose: bool = False,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        max_connections: int = DEFAULT_MAX_CONNECTIONS,
        max_cache_gib: float = DEFAULT_MAX_CACHE_GIB,
    ) -> None:
        if not max_cache_gib >= 0:
            raise TileServerError(f"max_cache_gib must be a number of GiB, at least 0, got {max_cache_gib}")
        if not 0 <= max_zoom <= HIGHEST_MAX_ZOOM:
            raise TileServerError(f"max_zoom must lie in 0..{HIGHEST_MAX_ZOOM}, got {max_zoom}")
        if not timeout_s > 0:
            raise TileServerError(f"timeout_s must be a positive number of seconds, got {timeout_s}")
        if max_connections < 1:
            raise TileServerError(f"max_connections must be at least 1, got {max_connections}")
        self.osm_path = Path(osm_path)
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self.host = host
        self.port = port
        self.max_zoom = max_zoom
        self.metatile = metatile
        self.verbose = verbose
        self.timeout_s = timeout_s
        self.max_connections = max_connections
        self.max_cache_bytes = int(max_cache_gib * 2**30)
        self._httpd: _TileHTTPServer | None = None
        self._thread: threading.Thread | None = None
        self._renderer: TileRenderer | None = None

    @property
    def store(self) -> FeatureStore:
        """The feature store being served (after :meth:`start`)."""
        return self.renderer.store

    @property
    def renderer(self) -> TileRenderer:
        """The tile renderer (its ``metatiles_rendered`` counts cold renders)."""
        if self._renderer is None:
            raise TileServerError("the tile server is not started")
        return self._renderer

    @property
    def url_template(self) -> str:
        """``http://HOST:PORT/{z}/{x}/{y}.png``, with the port actually bound."""
        if self._httpd is None:
            raise TileServerError("the tile server is not started")
        port = self._httpd.server_address[1]
        return f"http://{self.host}:{port}/{{z}}/{{x}}/{{y}}.png"

    def start(self) -> EmbeddedTileServer:
        """Build (or reuse) the store, bind the port and serve in a daemon thread."""
        if self._httpd is not None:
            return self
        store = build_store(self.osm_path, self.cache_dir)
        self._renderer = TileRenderer(store, self.cache_dir, self.metatile, self.max_cache_bytes)
        try:
            self._httpd = _TileHTTPServer(
                (self.host, self.port),
                self._renderer,
                self.max_zoom,
                self.verbose,
                self.timeout_s,
                self.max_connections,
            )
        except OSError as exc:
            raise TileServerError(f"cannot listen on {self.host}:{self.port}: {exc}") from exc
        self._thread = threading.Thread(target=self._httpd.serve_forever, name="tileserver", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving and release the port."""
        if self._httpd is None:
            return
        self._httpd.shutdown()
        self._httpd.server_close()
        if self._thread is not None:
            self._thread.join()
        self._httpd = None
        self._thread = None

    def __enter__(self) -> EmbeddedTileServer:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()
