"""The HTTP face of the embedded tile server: ``GET /{z}/{x}/{y}.png`` on 127.0.0.1, like any XYZ server.

The standard library's ``ThreadingHTTPServer`` is enough: tiles are served from the disk cache in well under
a millisecond, rendering happens in :class:`~.render.TileRenderer` (which serialises work per metatile), and
no dependency is added. HTTP/1.1 keep-alive lets the fetch stage's pooled session reuse connections.
"""

from __future__ import annotations

import re
import sys
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from types import TracebackType
from urllib.parse import urlsplit

from pipeline.errors import TileServerError
from pipeline.tileserver.render import TileRenderer
from pipeline.tileserver.store import FeatureStore, build_store, default_cache_dir

DEFAULT_MAX_ZOOM = 20
HIGHEST_MAX_ZOOM = 22
"""carto's widths stop growing at z20; z21/z22 are allowed on request (finer pixels, same line widths)."""

_TILE_PATH = re.compile(r"/(\d{1,9})/(\d{1,9})/(\d{1,9})\.png")


class _TileHTTPServer(ThreadingHTTPServer):
    daemon_threads = True  # request threads never keep the process alive
    request_queue_size = 128

    def __init__(
        self, address: tuple[str, int], renderer: TileRenderer, max_zoom: int, verbose: bool
    ) -> None:
        self.renderer = renderer
        self.max_zoom = max_zoom
        self.verbose = verbose
        super().__init__(address, _TileHandler)


class _TileHandler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    disable_nagle_algorithm = True  # headers and body go out as two writes; don't wait 40 ms between them
    server_version = "hmp-drl-tileserver/1"
    server: _TileHTTPServer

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
        except (TileServerError, RuntimeError) as exc:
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
    ) -> None:
        if not 0 <= max_zoom <= HIGHEST_MAX_ZOOM:
            raise TileServerError(f"max_zoom must lie in 0..{HIGHEST_MAX_ZOOM}, got {max_zoom}")
        self.osm_path = Path(osm_path)
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self.host = host
        self.port = port
        self.max_zoom = max_zoom
        self.metatile = metatile
        self.verbose = verbose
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
        self._renderer = TileRenderer(store, self.cache_dir, self.metatile)
        try:
            self._httpd = _TileHTTPServer((self.host, self.port), self._renderer, self.max_zoom, self.verbose)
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
