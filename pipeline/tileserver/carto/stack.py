"""Stand up the openstreetmap-carto stack on this machine: install, import, style, serve; and stop it.

Every step checks what is already there, so a second ``up`` finds the server running and returns. There is
no systemd here: PostgreSQL is started with ``pg_ctlcluster``, renderd in the foreground of its own session,
and a private Apache instance (its own configuration, only mod_tile, listening on 127.0.0.1 only), so that
nothing of the machine's own Apache set-up is touched. ``down`` stops exactly the processes ``up`` started,
by the pids it recorded; PostgreSQL only if ``up`` was the one that started it.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import requests

from pipeline.base import environment
from pipeline.base.errors import TileServerError
from pipeline.tileserver.carto.offline_style import (
    CARTO_COMMON,
    CARTO_STYLE,
    OCEAN_TABLES,
    external_tables,
    prepare_style,
)
from pipeline.tileserver.store import build_store, sea_polygons

PACKAGES = (
    "postgresql",
    "postgis",
    "postgresql-postgis",
    "osm2pgsql",
    "openstreetmap-carto",
    "openstreetmap-carto-common",
    "renderd",
    "libapache2-mod-tile",
    "apache2",
)
"""Debian packages of the stack; no label fonts: the style has no text. ``postgis`` is only the tools:
the server extension comes with ``postgresql-postgis``, which depends on ``postgresql-NN-postgis-3`` of the
default server (``postgis`` merely recommends it, and recommends are not installed)."""
RENDERD_USER = "_renderd"
APACHE_MODULES = Path("/usr/lib/apache2/modules")
URI = "/tile/"
MAX_ZOOM = 20
IMPORT_VERSION = "sea-1"
"""Recorded with the extract's sha256 in the database: bump when what :func:`_load` puts in changes, so
that databases loaded before are imported again (sea-1: the ocean tables hold the coastline's sea)."""


@dataclass
class StackState:
    """What ``up`` started and loaded, saved as ``state.json``."""

    port: int
    osm: str
    osm_sha256: str
    database: str = ""
    renderd_pid: int = 0
    apache_pid: int = 0
    started_postgres: str | None = None
    """The cluster ``up`` started (``15 main``), or None when it was already running."""
    import_version: str = ""
    """The :data:`IMPORT_VERSION` of the database it serves (empty: one loaded before the sea)."""

    @property
    def url_template(self) -> str:
        return f"http://127.0.0.1:{self.port}{URI}{{z}}/{{x}}/{{y}}.png"


def _fail(step: str, detail: str) -> TileServerError:
    return TileServerError(f"carto stack: {step}: {detail}")


def _run(step: str, command: list[str], **kwargs) -> str:
    """Run a command; on failure say which step failed and show the end of its output."""
    try:
        done = subprocess.run(command, capture_output=True, text=True, check=False, **kwargs)
    except FileNotFoundError as exc:
        raise _fail(step, f"{command[0]} is not installed") from exc
    if done.returncode != 0:
        tail = "\n".join((done.stdout + done.stderr).strip().splitlines()[-15:])
        raise _fail(step, f"`{' '.join(command)}` exited {done.returncode}:\n{tail}")
    return done.stdout


def _psql(step: str, sql: str, database: str = "postgres") -> str:
    return _run(
        step,
        [
            "runuser",
            "-u",
            "postgres",
            "--",
            "psql",
            "-qAt",
            "-v",
            "ON_ERROR_STOP=1",
            "-d",
            database,
            "-c",
            sql,
        ],
    )


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, PermissionError):
        return False
    return True


def _port_free(port: int) -> bool:
    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


FIRST_TILE_S = 300.0
"""How long ``up`` waits for its first tile: renderd loads the style, then renders z0's metatile."""
RETRY_S = 2.0


def first_tile(url_template: str, timeout_s: float) -> str | None:
    """Ask for the z0 tile until it comes as a PNG or ``timeout_s`` have passed: None once it came, else
    what the last answer was. mod_tile may answer 404 at once while renderd still loads its style."""
    url = url_template.format(z=0, x=0, y=0)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            response = requests.get(url, timeout=max(1.0, deadline - time.monotonic()))
            if response.status_code == 200 and response.content.startswith(b"\x89PNG"):
                return None
            last = f"HTTP {response.status_code} with {len(response.content)} bytes"
        except requests.RequestException as exc:
            last = f"{type(exc).__name__}: {exc}"
        if time.monotonic() + RETRY_S >= deadline:
            return last
        time.sleep(RETRY_S)


def log_tail(path: Path, lines: int = 15) -> str:
    """The last ``lines`` of a service's log, for an error that must explain itself after its folder is
    gone (a test or CI machine removes it)."""
    if not path.exists():
        return f"({path} does not exist)"
    return "\n".join(path.read_text(errors="replace").splitlines()[-lines:]) or f"({path} is empty)"


def load_state(state_dir: Path | None = None) -> StackState | None:
    """The running stack's state, if ``up`` recorded one (``state_dir`` defaults to ``HMP_CARTO_DIR``)."""
    path = (state_dir or environment.carto_dir()) / "state.json"
    return StackState(**json.loads(path.read_text())) if path.exists() else None


def check_prerequisites() -> None:
    """Root and apt: the stack is Debian packages and system services."""
    if os.geteuid() != 0:
        raise _fail("prerequisites", "must run as root (it installs Debian packages and starts services)")
    for tool in ("apt-get", "dpkg-query"):
        if shutil.which(tool) is None:
            raise _fail("prerequisites", f"{tool} not found: this needs a Debian or Ubuntu machine")


def install_packages() -> list[str]:
    """Install what is missing of :data:`PACKAGES`; returns what was installed."""
    installed = installed_packages()
    missing = [package for package in PACKAGES if package not in installed]
    if missing:
        env = environment.child_environment(DEBIAN_FRONTEND="noninteractive")
        _run("apt-get update", ["apt-get", "update"], env=env)
        _run("install packages", ["apt-get", "install", "-y", "--no-install-recommends", *missing], env=env)
    return missing


def installed_packages() -> set[str]:
    """Names of the installed Debian packages and of the virtual packages they provide."""
    listing = _run("list packages", ["dpkg-query", "-W", "-f=${db:Status-Abbrev}|${Package}|${Provides}\n"])
    names = set()
    for line in listing.splitlines():
        status, package, provides = line.split("|", 2)
        if status.startswith("ii"):
            names.add(package)
            names.update(p.split()[0] for p in provides.split(",") if p.strip())
    return names


def start_postgres() -> str | None:
    """Start the first PostgreSQL cluster if it is down; return its name if this call started it."""
    clusters = _run("find the PostgreSQL cluster", ["pg_lsclusters", "--no-header"]).split()
    if len(clusters) < 4:
        raise _fail("find the PostgreSQL cluster", "pg_lsclusters lists no cluster")
    version, name, status = clusters[0], clusters[1], clusters[3]
    if status == "online":
        return None
    _run("start PostgreSQL", ["pg_ctlcluster", version, name, "start"])
    return f"{version} {name}"


def import_extract(osm: Path, database: str, sha256: str) -> bool:
    """(Re)create ``database`` from the extract with osm2pgsql and carto's style and Lua transform.

    Skipped when the database already holds this extract (its sha256 is stored in the database).
    """
    exists = _psql("look for the database", f"SELECT 1 FROM pg_database WHERE datname = '{database}'")
    if exists.strip() == "1":
        # A database whose import never finished has no hmp_extract table: it is made again.
        loaded = _psql("read the loaded extract", "SELECT to_regclass('hmp_extract') IS NOT NULL", database)
        stored = (
            _psql("read the loaded extract", "SELECT sha256 FROM hmp_extract", database)
            if loaded.strip() == "t"
            else ""
        )
        if stored.strip() == _import_key(sha256):
            return False
        _psql("drop the old database", f"DROP DATABASE {database}")
    _psql("create the database", f"CREATE DATABASE {database}")
    try:
        _load(osm, database, sha256)
    except TileServerError:
        _psql("drop the half-imported database", f"DROP DATABASE IF EXISTS {database}")
        raise
    return True


def _import_key(sha256: str) -> str:
    return f"{sha256}:{IMPORT_VERSION}"


def _bytea(data: bytes) -> str:
    """A bytea literal in hex form (standard_conforming_strings, PostgreSQL's default)."""
    return f"'\\x{data.hex()}'::bytea"


def ocean_sql(sea: list[bytes]) -> str:
    """SQL that makes carto's ocean tables and fills both with ``sea`` (EPSG:3857 WKB polygons).

    carto downloads them from osmcoastline's planet-wide run; offline they hold the embedded store's sea,
    so that both servers agree on coastal maps.
    """
    statements = []
    for table in OCEAN_TABLES:
        statements.append(f"CREATE TABLE IF NOT EXISTS {table} (way geometry(Geometry, 3857));")
        statements.extend(
            f"INSERT INTO {table} (way) VALUES (ST_SetSRID(ST_GeomFromWKB({_bytea(wkb)}), 3857));"
            for wkb in sea
        )
        statements.append(f"CREATE INDEX IF NOT EXISTS {table}_way_idx ON {table} USING gist (way);")
    return "\n".join(statements)


def _psql_script(step: str, sql: str, database: str) -> str:
    """Run ``sql`` through psql's standard input (a polygon's WKB may be longer than an argument may be)."""
    command = ["runuser", "-u", "postgres", "--", "psql", "-qAt", "-v", "ON_ERROR_STOP=1", "-d", database]
    return _run(step, command, input=sql)


def _load(osm: Path, database: str, sha256: str) -> None:
    """Fill a new database: osm2pgsql with carto's style and Lua transform, indexes, the sea, grants."""
    _psql("enable PostGIS", "CREATE EXTENSION postgis; CREATE EXTENSION hstore;", database)
    _run(
        "import the extract (osm2pgsql)",
        [
            "runuser",
            "-u",
            "postgres",
            "--",
            "osm2pgsql",
            "-G",
            "--hstore",
            "--style",
            str(CARTO_COMMON / "openstreetmap-carto.style"),
            "--tag-transform-script",
            str(CARTO_COMMON / "openstreetmap-carto.lua"),
            "-d",
            database,
            str(osm),
        ],
    )
    indexes = (CARTO_COMMON / "indexes.sql").read_text()
    _psql("create carto's indexes", indexes, database)
    # The ocean tables come from an internet download: here, from the extract's coastline.
    _psql_script("load the sea into the ocean tables", ocean_sql(sea_polygons(build_store(osm))), database)
    _psql(
        "let renderd read",
        f"DO $$ BEGIN CREATE ROLE {RENDERD_USER} LOGIN; EXCEPTION WHEN duplicate_object THEN "
        f"NULL; END $$; GRANT SELECT ON ALL TABLES IN SCHEMA public TO {RENDERD_USER};",
        database,
    )
    _psql(
        "record the extract",
        f"CREATE TABLE hmp_extract (sha256 text); INSERT INTO hmp_extract VALUES "
        f"('{_import_key(sha256)}'); GRANT SELECT ON hmp_extract TO {RENDERD_USER};",
        database,
    )


def write_configs(state_dir: Path, database: str, port: int) -> tuple[Path, Path]:
    """The label-free style, renderd's configuration and the private Apache configuration."""
    state_dir.mkdir(parents=True, exist_ok=True)
    state_dir.chmod(0o755)  # renderd and Apache run as other users
    style_dir = state_dir / "style"
    style_dir.mkdir(parents=True, exist_ok=True)
    symbols = style_dir / "symbols"
    if not symbols.exists():
        symbols.symlink_to(CARTO_COMMON / "symbols")
    style = style_dir / "style.xml"
    missing = [t for t in external_tables() if t not in OCEAN_TABLES]
    prepare_style(CARTO_STYLE, style, database, symbols, missing)
    run_dir, tiles = state_dir / "run", state_dir / "tiles"
    for directory in (run_dir, tiles):
        directory.mkdir(parents=True, exist_ok=True)
        shutil.chown(directory, RENDERD_USER, RENDERD_USER)
    renderd_conf = state_dir / "renderd.conf"
    renderd_conf.write_text(
        f"[renderd]\nsocketname={run_dir}/renderd.sock\nstats_file={run_dir}/renderd.stats\nnum_threads=2\n"
        f"tile_dir={tiles}\n\n[mapnik]\nplugins_dir={_mapnik_plugins()}\nfont_dir=/usr/share/fonts\n"
        f"font_dir_recurse=true\n\n[carto]\nURI={URI}\nTILEDIR={tiles}\nXML={style}\nHOST=127.0.0.1\n"
        f"TILESIZE=256\nMINZOOM=0\nMAXZOOM={MAX_ZOOM}\n"
    )
    apache_dir = state_dir / "apache"
    apache_dir.mkdir(exist_ok=True)
    apache_conf = apache_dir / "httpd.conf"
    apache_conf.write_text(
        f'ServerRoot "/etc/apache2"\nDefaultRuntimeDir {apache_dir}\nPidFile {apache_dir}/apache.pid\n'
        f"Mutex file:{apache_dir} default\nListen 127.0.0.1:{port}\nServerName 127.0.0.1\n"
        f"User www-data\nGroup www-data\nErrorLog {apache_dir}/error.log\nLogLevel warn\n"
        f"LoadModule mpm_event_module {APACHE_MODULES}/mod_mpm_event.so\n"
        f"LoadModule authz_core_module {APACHE_MODULES}/mod_authz_core.so\n"
        f"LoadModule tile_module {APACHE_MODULES}/mod_tile.so\n"
        f"<VirtualHost 127.0.0.1:{port}>\n  LoadTileConfigFile {renderd_conf}\n"
        f"  ModTileRenderdSocketName {run_dir}/renderd.sock\n  ModTileTileDir {tiles}\n"
        f"  ModTileRequestTimeout 30\n  ModTileMissingRequestTimeout 120\n</VirtualHost>\n"
    )
    return renderd_conf, apache_conf


def _mapnik_plugins() -> Path:
    found = sorted(Path("/usr/lib/mapnik").glob("*/input"))
    if not found:
        raise _fail("find Mapnik's input plugins", "no /usr/lib/mapnik/*/input (is libmapnik installed?)")
    return found[-1]


def start_renderd(state_dir: Path, renderd_conf: Path) -> int:
    log = open(state_dir / "renderd.log", "ab")  # noqa: SIM115 (renderd keeps it open)
    process = subprocess.Popen(
        ["runuser", "-u", RENDERD_USER, "--", "renderd", "-f", "-c", str(renderd_conf)],
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    socket_path = state_dir / "run" / "renderd.sock"
    deadline = time.monotonic() + 30
    while not socket_path.exists():
        if process.poll() is not None or time.monotonic() > deadline:
            raise _fail(
                "start renderd", f"it did not open its socket:\n{log_tail(state_dir / 'renderd.log')}"
            )
        time.sleep(0.1)
    return process.pid


def start_apache(apache_conf: Path) -> int:
    _run("start Apache with mod_tile", ["apache2", "-f", str(apache_conf), "-k", "start"])
    pid_file = apache_conf.parent / "apache.pid"
    deadline = time.monotonic() + 15
    while not pid_file.exists():
        if time.monotonic() > deadline:
            error_log = log_tail(apache_conf.parent / "error.log")
            raise _fail("start Apache with mod_tile", f"no pid file; its error.log ends:\n{error_log}")
        time.sleep(0.1)
    return int(pid_file.read_text().strip())


def up(osm: Path, port: int = 8080, state_dir: Path | None = None, log=print) -> StackState:
    """Bring the stack up (or find it up) serving ``osm`` on 127.0.0.1:``port``; its state goes to
    ``state_dir`` (default ``HMP_CARTO_DIR``)."""
    state_dir = state_dir or environment.carto_dir()
    osm = osm.resolve()
    if not osm.is_file():
        raise _fail("read the extract", f"no file {osm}")
    sha256 = hashlib.sha256(osm.read_bytes()).hexdigest()
    state = load_state(state_dir)
    if state is not None:
        if (
            state.osm_sha256 == sha256
            and state.import_version == IMPORT_VERSION
            and state.port == port
            and _alive(state.renderd_pid)
            and _alive(state.apache_pid)
            and first_tile(state.url_template, timeout_s=30.0) is None
        ):
            log(f"already up: {state.url_template}")
            return state
        log("a previous stack is recorded but not serving this extract on this port: restarting it")
        down(state_dir, log=log)
    check_prerequisites()
    if not _port_free(port):
        raise _fail("check the port", f"127.0.0.1:{port} is taken by another program; choose PORT=...")
    started = time.monotonic()
    installed = install_packages()
    log(f"packages: {'installed ' + ', '.join(installed) if installed else 'all present'}")
    state = StackState(port, str(osm), sha256, import_version=IMPORT_VERSION)
    try:
        state.started_postgres = start_postgres()
        state.database = "gis_" + re.sub(r"[^a-z0-9_]", "_", osm.name.split(".")[0].lower())
        imported = import_extract(osm, state.database, sha256)
        log(f"database {state.database}: {'imported' if imported else 'already holds'} {osm.name}")
        if imported:
            shutil.rmtree(state_dir / "tiles", ignore_errors=True)  # tiles of another extract
        renderd_conf, apache_conf = write_configs(state_dir, state.database, port)
        style = state_dir / "style" / "style.xml"
        if subprocess.run(["runuser", "-u", RENDERD_USER, "--", "test", "-r", str(style)]).returncode:
            raise _fail(
                "check the state folder",
                f"renderd runs as {RENDERD_USER} and cannot read {state_dir}: "
                "use a folder other users may enter (HMP_CARTO_DIR, default /var/lib/hmp-drl-carto)",
            )
        state.renderd_pid = start_renderd(state_dir, renderd_conf)
        state.apache_pid = start_apache(apache_conf)
        if (last := first_tile(state.url_template, FIRST_TILE_S)) is not None:
            raise _fail(
                "serve a tile",
                f"{state.url_template.format(z=0, x=0, y=0)} gave no PNG in {FIRST_TILE_S:.0f} s "
                f"(last: {last}); renderd.log ends:\n{log_tail(state_dir / 'renderd.log')}\n"
                f"Apache's error.log ends:\n{log_tail(state_dir / 'apache' / 'error.log')}",
            )
    except BaseException:
        _stop(state, log)  # leave nothing running that no state file would let `down` find
        raise
    (state_dir / "state.json").write_text(json.dumps(asdict(state), indent=1))
    log(f"serving {state.url_template} (up in {time.monotonic() - started:.1f} s)")
    return state


def _stop(state: StackState, log=print) -> None:
    """Stop the processes recorded in ``state``: Apache, renderd, and PostgreSQL if ``up`` started it."""
    for name, pid in (("Apache", state.apache_pid), ("renderd", state.renderd_pid)):
        if pid and _alive(pid):
            if name == "renderd":
                os.killpg(pid, signal.SIGTERM)  # runuser and renderd, its own session
            else:
                os.kill(pid, signal.SIGTERM)
            deadline = time.monotonic() + 10
            while _alive(pid) and time.monotonic() < deadline:
                time.sleep(0.1)
            log(f"stopped {name} (pid {pid})")
    if state.started_postgres:
        version, name = state.started_postgres.split()
        _run("stop PostgreSQL", ["pg_ctlcluster", version, name, "stop"])
        log(f"stopped PostgreSQL {state.started_postgres}")


def down(state_dir: Path | None = None, log=print) -> bool:
    """Stop exactly what ``up`` started; False when nothing was recorded."""
    state_dir = state_dir or environment.carto_dir()
    state = load_state(state_dir)
    if state is None:
        log("no carto stack recorded as running")
        return False
    _stop(state, log)
    (state_dir / "state.json").unlink()
    return True
