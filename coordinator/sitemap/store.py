"""The site map store: one SQLite file on the coordinator laptop holding what the crew and the robots found.

- **markers** (``M1``, ``M2``, ...): a kind (survivor, hazard, void, landmark), a site-frame position, a note,
  created/updated times (UTC) and a retired flag. Markers are never deleted: every create, edit and retire
  is a row of ``marker_history`` (who, when, the old and new values);
- **coverage**: where a camera has seen (a footprint polygon in the site frame, as WKT), at what ground
  sample distance (m/px), with which camera, when (``record_coverage``, called by the scan);
- **daughter robots**: the registered robots, their tracks (time, x, y, heading, source;
  ``record_track_point``) and survivor reports linked to markers (``record_survivor_report``). A point or
  report from an unregistered robot, with a time that is not finite, too far in the future, or not after the
  robot's last point, or with a bad value, is dropped: the call returns why and the reason is counted in the
  store (``drop_counts``);
- **site**: the site's name and WGS-84 origin when the map was made. Positions are kept in the site frame, so
  a map refuses a site file of another name or whose origin has moved (the markers would move with it).

Durability: WAL journal, ``synchronous=FULL`` (a change is on disk when its call returns, power cut included),
foreign keys on, each change one transaction (a marker and its history row commit together), so a SIGKILL
at any moment leaves the store as it was before or after a change. The schema's version is ``PRAGMA
user_version`` and the file is marked with ``PRAGMA application_id``: another SQLite file, or a map of an
unknown (newer) schema, is refused naming it. Several processes may use one map at once (the CLI beside the
coordinator): a writer waits up to ``BUSY_TIMEOUT_S`` for another's transaction.

Plain SQLite rather than GeoPackage: a GeoPackage needs a registered CRS, and the site frame is a local
tangent plane that no EPSG code names; GIS tools get WGS-84 GeoJSON and KML from ``coordinator.sitemap.export``.
Times: ``*_utc`` columns are ISO 8601 text (UTC), ``time_s`` columns UNIX seconds. docs/sitemap.md.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import math
import re
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.errors import GEOSException

from coordinator.errors import InputError, Refusal
from coordinator.model import limits, validate
from coordinator.model.geodesy import LocalFrame
from coordinator.model.polygons import signed_distance_m
from coordinator.model.site import Site

SCHEMA_VERSION = 1
APPLICATION_ID = 0x5244_4D50  # "RDMP": an RDCR site map
MARKER_KINDS = ("survivor", "hazard", "void", "landmark")
MAX_TEXT_CHARS = 1000  # a note, a report, an operator's name
MAX_LISTED_NAMES = 20  # an unknown marker's message lists at most this many of the known ones
BUSY_TIMEOUT_S = 5.0
# A daughter robot's clock may run ahead of the laptop's by this much before its points are dropped.
FUTURE_SKEW_S = 5.0
# The ground sample distance of a coverage record: (0, 10] m per pixel.
GROUND_SAMPLE_DISTANCE_M = limits.Range(0.0, 10.0, "m/px", low_open=True)
# Where two site-file origins count as the same point.
ORIGIN_TOLERANCE_M = 1e-3
WKT_DECIMALS = 4  # footprints kept to 0.1 mm
# Why a daughter robot's point or report was dropped: the store's own checks, then those of the coordinator's
# link that receives the reports (``count_drop``: not decoded or of another version, not signed right, no
# end-effector position at the report's time to convert it with).
DROP_REASONS = ("unknown_robot", "bad_time", "future_time", "out_of_order", "bad_value",
                "malformed", "unauthenticated", "no_tether_point")

_SCHEMA = """
CREATE TABLE site (
    singleton INTEGER PRIMARY KEY CHECK (singleton = 1),
    name TEXT NOT NULL,
    origin_latitude_deg REAL NOT NULL,
    origin_longitude_deg REAL NOT NULL,
    origin_height_m REAL NOT NULL,
    created_utc TEXT NOT NULL
) STRICT;
CREATE TABLE marker (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL UNIQUE,
    kind TEXT NOT NULL CHECK (kind IN ('survivor', 'hazard', 'void', 'landmark')),
    x_m REAL NOT NULL,
    y_m REAL NOT NULL,
    z_m REAL NOT NULL,
    note TEXT NOT NULL,
    created_utc TEXT NOT NULL,
    updated_utc TEXT NOT NULL,
    retired INTEGER NOT NULL CHECK (retired IN (0, 1))
) STRICT;
CREATE TABLE marker_history (
    id INTEGER PRIMARY KEY,
    marker_id INTEGER NOT NULL REFERENCES marker (id),
    action TEXT NOT NULL CHECK (action IN ('create', 'edit', 'retire')),
    operator TEXT NOT NULL,
    time_utc TEXT NOT NULL,
    old_json TEXT,
    new_json TEXT NOT NULL,
    comment TEXT NOT NULL
) STRICT;
CREATE INDEX marker_history_by_marker ON marker_history (marker_id);
CREATE TABLE coverage (
    id INTEGER PRIMARY KEY,
    footprint_wkt TEXT NOT NULL,
    ground_sample_distance_m REAL NOT NULL CHECK (ground_sample_distance_m > 0),
    camera TEXT NOT NULL,
    time_s REAL NOT NULL
) STRICT;
CREATE TABLE robot (
    id TEXT PRIMARY KEY,
    note TEXT NOT NULL,
    registered_utc TEXT NOT NULL
) STRICT;
CREATE TABLE track_point (
    id INTEGER PRIMARY KEY,
    robot_id TEXT NOT NULL REFERENCES robot (id),
    time_s REAL NOT NULL,
    x_m REAL NOT NULL,
    y_m REAL NOT NULL,
    heading_rad REAL,
    source TEXT NOT NULL
) STRICT;
CREATE INDEX track_point_by_robot ON track_point (robot_id, time_s);
CREATE TABLE survivor_report (
    id INTEGER PRIMARY KEY,
    marker_id INTEGER NOT NULL REFERENCES marker (id),
    robot_id TEXT REFERENCES robot (id),
    time_s REAL NOT NULL,
    text TEXT NOT NULL,
    operator TEXT NOT NULL
) STRICT;
CREATE TABLE dropped (
    reason TEXT PRIMARY KEY,
    count INTEGER NOT NULL,
    last_utc TEXT NOT NULL,
    last_detail TEXT NOT NULL
) STRICT;
"""


def map_file_name(site_name: str) -> str:
    """The default file name of a site's map: ``sitemap-<site>.sqlite`` (characters other than letters, digits and
    ``_.-`` of the name as ``_``), in the state directory of the CLI or of the coordinator service."""
    return f"sitemap-{re.sub(r'[^A-Za-z0-9_.-]', '_', site_name)}.sqlite"


def utc_text(time_s: float) -> str:
    """UNIX seconds as ISO 8601 UTC to the millisecond (the store's ``*_utc`` columns)."""
    return dt.datetime.fromtimestamp(time_s, dt.UTC).isoformat(timespec="milliseconds")


@dataclass(frozen=True)
class Marker:
    """A marker as the store holds it."""

    name: str
    kind: str
    position_m: tuple[float, float, float]  # site frame
    note: str
    created_utc: str
    updated_utc: str
    retired: bool

    def values(self) -> dict[str, Any]:
        """What an edit may change, as the history rows record it."""
        x_m, y_m, z_m = self.position_m
        return {"kind": self.kind, "x_m": x_m, "y_m": y_m, "z_m": z_m, "note": self.note, "retired": self.retired}

    def to_dict(self) -> dict[str, Any]:
        """JSON-able."""
        return {**asdict(self), "position_m": list(self.position_m)}


@dataclass(frozen=True)
class HistoryEntry:
    """One create, edit or retire of a marker: who, when, the values before (None for a create) and after."""

    marker: str
    action: str
    operator: str
    time_utc: str
    old: dict[str, Any] | None
    new: dict[str, Any]
    comment: str


@dataclass(frozen=True)
class CoverageRecord:
    """Where one camera frame saw the ground."""

    record_id: int
    footprint: shapely.Polygon  # site frame, metres
    ground_sample_distance_m: float  # metres on the ground per pixel
    camera: str
    time_s: float  # UNIX


def seen_ground(records: Sequence[CoverageRecord]) -> shapely.Geometry:
    """The ground the records' footprints cover together (an empty geometry for none)."""
    return shapely.union_all([record.footprint for record in records])


@dataclass(frozen=True)
class TrackPoint:
    """One position report of a daughter robot (site frame)."""

    robot_id: str
    time_s: float  # UNIX
    x_m: float
    y_m: float
    heading_rad: float | None  # counter-clockwise from the site frame's x (east); None when not known
    source: str  # what measured it: odometry, tether, a beacon, ...


@dataclass(frozen=True)
class SurvivorReport:
    """What was found at a marker, from a daughter robot's operator."""

    marker: str
    robot_id: str | None
    time_s: float  # UNIX
    text: str
    operator: str


@dataclass(frozen=True)
class Dropped:
    """Why a daughter robot's point or report was not stored (the reason is counted in the store)."""

    reason: str  # one of DROP_REASONS
    detail: str


def _text(value: Any, what: str, *, allow_empty: bool = True) -> str:
    """One line of printable text (no control or bidi-override characters), at most MAX_TEXT_CHARS."""
    if not isinstance(value, str) or not value.isprintable() or len(value) > MAX_TEXT_CHARS or (
            not allow_empty and not value.strip()):
        shown = repr(value) if len(repr(value)) <= 60 else repr(value)[:57] + "..."
        raise InputError(f"{what}: expected {'' if allow_empty else 'non-empty '}printable text on one line of at "
                         f"most {MAX_TEXT_CHARS} characters, got {shown}")
    return value


def _kind(kind: Any) -> str:
    if kind not in MARKER_KINDS:
        raise InputError(f"marker kind {kind!r} is not one of {', '.join(MARKER_KINDS)}")
    return str(kind)


class SiteMap:
    """The site map store at ``path``: opened, or made for ``site`` when the file does not exist yet.

    ``site``: the site file the map belongs to, needed to make a map and to check positions against the
    site's outline; a map of another site name or frame origin is refused (Refusal). Without it the map
    opens as it is (listing, history, export in the frame it was made with). ``clock``: UNIX seconds.
    Thread-safe; ``close()`` (or ``with``) when done.
    """

    def __init__(self, path: str | Path, site: Site | None = None, *, clock: Callable[[], float] = time.time,
                 future_skew_s: float = FUTURE_SKEW_S) -> None:
        self.path = Path(path)
        self.site = site
        self.clock = clock
        self.future_skew_s = future_skew_s
        self._lock = threading.Lock()
        if not self.path.exists() and site is None:
            raise InputError(f"no site map at {self.path} (the first marker made with the site file creates it)")
        if not self.path.parent.is_dir():
            raise InputError(f"cannot make the site map {self.path}: folder {self.path.parent} does not exist")
        try:
            self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False,
                                       timeout=BUSY_TIMEOUT_S)
        except sqlite3.Error as error:
            raise InputError(f"cannot open the site map {self.path}: {error}") from None
        try:
            self._open(site)
        except BaseException:
            self._db.close()
            raise

    # ------------------------------------------------------------------------------------- opening

    def _open(self, site: Site | None) -> None:
        try:
            self._db.execute("PRAGMA foreign_keys = ON")
            self._db.execute("PRAGMA synchronous = FULL")
            application_id = self._db.execute("PRAGMA application_id").fetchone()[0]
            version = self._db.execute("PRAGMA user_version").fetchone()[0]
            tables = self._db.execute("SELECT count(*) FROM sqlite_master").fetchone()[0]
        except sqlite3.OperationalError as error:  # locked beyond BUSY_TIMEOUT_S, unreadable
            raise Refusal(f"cannot open the site map {self.path}: {error}") from None
        except sqlite3.DatabaseError as error:
            raise InputError(f"{self.path} is not an RDCR site map ({error})") from None
        if application_id == 0 and version == 0 and tables == 0:
            self._create(site)
        elif application_id != APPLICATION_ID:
            raise InputError(f"{self.path} is not an RDCR site map (an SQLite file of application id "
                             f"{application_id:#x}, not {APPLICATION_ID:#x})")
        elif version != SCHEMA_VERSION:
            raise Refusal(f"{self.path} is a site map of schema version {version}; this RDCR reads version "
                          f"{SCHEMA_VERSION} only (use the RDCR that made it)")
        try:
            journal = self._db.execute("PRAGMA journal_mode").fetchone()[0]
            problems = [row[0] for row in self._db.execute("PRAGMA quick_check")]
            row = self._db.execute("SELECT name, origin_latitude_deg, origin_longitude_deg, origin_height_m "
                                   "FROM site").fetchone() if problems == ["ok"] else None
        except sqlite3.OperationalError as error:
            raise Refusal(f"cannot open the site map {self.path}: {error}") from None
        except sqlite3.DatabaseError as error:
            problems = [str(error)]
        if problems != ["ok"] or row is None:
            raise Refusal(f"{self.path} is damaged ({'; '.join(problems[:3]) or 'no site row'}); keep it for "
                          "recovery and start a new map with --map")
        if journal != "wal":
            raise InputError(f"{self.path}: cannot use a write-ahead journal (is the folder read-only?)")
        self.site_name: str = row[0]
        self.frame = LocalFrame(row[1], row[2], row[3])
        if site is not None:
            self._check_site(site)

    def _create(self, site: Site | None) -> None:
        if site is None:
            raise InputError(f"{self.path} is an empty file, not a site map (give the site file to make one)")
        try:
            self._db.execute("PRAGMA journal_mode = WAL")
            with self._transaction() as db:
                if db.execute("SELECT count(*) FROM sqlite_master").fetchone()[0]:
                    return  # another process made it meanwhile
                for statement in _SCHEMA.split(";"):  # executescript() would commit the transaction first
                    if statement.strip():
                        db.execute(statement)
                db.execute("INSERT INTO site VALUES (1, ?, ?, ?, ?, ?)",
                           (site.name, site.frame.origin_latitude_deg, site.frame.origin_longitude_deg,
                            site.frame.origin_height_m, utc_text(self.clock())))
                db.execute(f"PRAGMA application_id = {APPLICATION_ID}")
                db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        except sqlite3.OperationalError as error:
            raise InputError(f"cannot make the site map {self.path}: {error}") from None

    def _check_site(self, site: Site) -> None:
        if site.name != self.site_name:
            raise Refusal(f"{self.path} is the site map of site '{self.site_name}', not of '{site.name}' "
                          f"({site.source}); give that site's file, or another map with --map")
        moved_m = float(np.linalg.norm(site.frame.origin_ecef_m - self.frame.origin_ecef_m))
        if moved_m > ORIGIN_TOLERANCE_M:
            raise Refusal(f"{site.source}: the frame origin is {moved_m:.3f} m from the one site map {self.path} was "
                          f"made with ({self.frame.origin_latitude_deg}, {self.frame.origin_longitude_deg}, "
                          f"{self.frame.origin_height_m} m); its positions are in that frame and would move: "
                          "restore the origin, or start another map with --map")

    @contextlib.contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        """One write transaction (BEGIN IMMEDIATE: the write lock at once), committed when the block ends,
        rolled back when it raises."""
        with self._lock:
            try:
                self._db.execute("BEGIN IMMEDIATE")
                yield self._db
                self._db.execute("COMMIT")
            except BaseException as error:
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                if isinstance(error, sqlite3.Error):  # busy beyond BUSY_TIMEOUT_S, disk full, I/O error
                    raise Refusal(f"cannot write the site map {self.path}: {error}") from None
                raise

    def _read(self, sql: str, parameters: Sequence[Any] = ()) -> list[tuple[Any, ...]]:
        with self._lock:
            try:
                return self._db.execute(sql, parameters).fetchall()
            except sqlite3.Error as error:
                raise Refusal(f"cannot read the site map {self.path}: {error}") from None

    def close(self) -> None:
        """Close the store (its WAL is checkpointed into the file when the last connection closes)."""
        with self._lock:
            self._db.close()

    def __enter__(self) -> SiteMap:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def schema_version(self) -> int:
        """The store's schema version (``PRAGMA user_version``)."""
        return int(self._read("PRAGMA user_version")[0][0])

    # ------------------------------------------------------------------------------------- markers

    def _position(self, position_m: Sequence[float]) -> tuple[float, float, float]:
        """A site-frame position inside the site's outline; InputError naming it and the site otherwise."""
        if len(position_m) != 3:
            raise InputError(f"a marker position is [x, y, z] in metres, got {list(position_m)}")
        x_m, y_m, z_m = (validate.number(value, "", f"marker {axis}", limits.COORDINATE_M)
                         for axis, value in zip("xyz", position_m, strict=True))
        if self.site is None:
            raise InputError("a marker position is checked against the site's outline: open the map with its site "
                             "file (--site)")
        if not self.site.outline_contains(np.array([[x_m, y_m]]))[0]:
            beyond_m = float(signed_distance_m(self.site.outline_m, np.array([[x_m, y_m]]))[0])
            raise InputError(f"marker position ({x_m:g}, {y_m:g}) m is outside the outline of site "
                             f"'{self.site.name}' by {beyond_m:.2f} m ({self.site.outline_source})")
        return x_m, y_m, z_m

    def _marker_row(self, db: sqlite3.Connection, name: Any) -> tuple[Any, ...]:
        """The row (id, name, kind, x, y, z, note, created, updated, retired) of marker ``name``; InputError
        naming the known markers when there is none."""
        text = name.strip().upper() if isinstance(name, str) else name
        row = db.execute("SELECT * FROM marker WHERE name = ?", (text,)).fetchone() if isinstance(text, str) else None
        if row is None:
            names = [f"{known}{' (retired)' if retired else ''}"
                     for known, retired in db.execute("SELECT name, retired FROM marker ORDER BY id")]
            listed = ", ".join(names[-MAX_LISTED_NAMES:])
            if len(names) > MAX_LISTED_NAMES:
                listed = f"..., {listed} (newest {MAX_LISTED_NAMES} of {len(names)})"
            raise InputError(f"unknown marker {name!r} in {self.path} (markers: {listed or 'none yet'})")
        return row

    @staticmethod
    def _marker(row: tuple[Any, ...]) -> Marker:
        _, name, kind, x_m, y_m, z_m, note, created, updated, retired = row
        return Marker(name, kind, (x_m, y_m, z_m), note, created, updated, bool(retired))

    @staticmethod
    def _log(db: sqlite3.Connection, marker_id: int, action: str, operator: str, now_utc: str, old: Marker | None,
             new: Marker, comment: str = "") -> None:
        db.execute("INSERT INTO marker_history (marker_id, action, operator, time_utc, old_json, new_json, comment) "
                   "VALUES (?, ?, ?, ?, ?, ?, ?)",
                   (marker_id, action, operator, now_utc, None if old is None else json.dumps(old.values()),
                    json.dumps(new.values()), comment))

    def add_marker(self, kind: str, position_m: Sequence[float], *, operator: str, note: str = "") -> Marker:
        """Make the next marker (``M<n>``) of ``kind`` at a site-frame position inside the site's outline; its
        history's first row names ``operator``. InputError (nothing stored) for a bad kind, position or text."""
        kind = _kind(kind)
        x_m, y_m, z_m = self._position(position_m)
        note = _text(note, "marker note")
        operator = _text(operator, "operator", allow_empty=False)
        now_utc = utc_text(self.clock())
        with self._transaction() as db:
            return self._insert_marker(db, kind, (x_m, y_m, z_m), note, operator, now_utc)[1]

    def _insert_marker(self, db: sqlite3.Connection, kind: str, position_m: tuple[float, float, float], note: str,
                       operator: str, now_utc: str) -> tuple[int, Marker]:
        """Insert the next marker and its history's create row (in the caller's transaction): its id and it."""
        number = db.execute("SELECT coalesce(max(id), 0) + 1 FROM marker").fetchone()[0]
        marker = Marker(f"M{number}", kind, position_m, note, now_utc, now_utc, False)
        db.execute("INSERT INTO marker VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, 0)",
                   (number, marker.name, kind, *position_m, note, now_utc, now_utc))
        self._log(db, number, "create", operator, now_utc, None, marker)
        return number, marker

    def edit_marker(self, name: str, *, operator: str, kind: str | None = None, note: str | None = None,
                    position_m: Sequence[float] | None = None) -> Marker:
        """Change a marker's kind, note or position (the others stay); the old and new values go to its history.
        InputError for an unknown name, a bad value or an edit that changes nothing; Refusal for a retired marker."""
        kind = None if kind is None else _kind(kind)
        note = None if note is None else _text(note, "marker note")
        position = None if position_m is None else self._position(position_m)
        operator = _text(operator, "operator", allow_empty=False)
        now_utc = utc_text(self.clock())
        with self._transaction() as db:
            row = self._marker_row(db, name)
            old = self._marker(row)
            if old.retired:
                raise Refusal(f"marker {old.name} is retired (since {old.updated_utc}): a retired marker stays as "
                              "it was; make a new one")
            new = Marker(old.name, kind or old.kind, position or old.position_m, old.note if note is None else note,
                         old.created_utc, now_utc, False)
            if new.values() == old.values():
                raise InputError(f"marker {old.name}: the edit changes nothing (give --kind, --note or a position "
                                 "that differs)")
            db.execute("UPDATE marker SET kind = ?, x_m = ?, y_m = ?, z_m = ?, note = ?, updated_utc = ? WHERE id = ?",
                       (new.kind, *new.position_m, new.note, now_utc, row[0]))
            self._log(db, row[0], "edit", operator, now_utc, old, new)
        return new

    def retire_marker(self, name: str, *, operator: str, comment: str = "") -> Marker:
        """Retire a marker (it stays in the store and its history, hidden from the active list); ``comment``
        says why. InputError for an unknown name; Refusal if it is already retired."""
        comment = _text(comment, "retire note")
        operator = _text(operator, "operator", allow_empty=False)
        now_utc = utc_text(self.clock())
        with self._transaction() as db:
            row = self._marker_row(db, name)
            old = self._marker(row)
            if old.retired:
                raise Refusal(f"marker {old.name} was already retired at {old.updated_utc}")
            new = Marker(old.name, old.kind, old.position_m, old.note, old.created_utc, now_utc, True)
            db.execute("UPDATE marker SET retired = 1, updated_utc = ? WHERE id = ?", (now_utc, row[0]))
            self._log(db, row[0], "retire", operator, now_utc, old, new, comment)
        return new

    def marker(self, name: str) -> Marker:
        """The marker ``name`` (case and surrounding spaces ignored); InputError naming the known ones."""
        with self._lock:
            return self._marker(self._marker_row(self._db, name))

    def markers(self, *, include_retired: bool = False) -> list[Marker]:
        """Markers in the order they were made, the retired ones only when asked."""
        rows = self._read("SELECT * FROM marker" + ("" if include_retired else " WHERE retired = 0") + " ORDER BY id")
        return [self._marker(row) for row in rows]

    def history(self, name: str) -> list[HistoryEntry]:
        """Every create, edit and retire of marker ``name``, oldest first; InputError naming the known ones."""
        with self._lock:
            row = self._marker_row(self._db, name)
            rows = self._db.execute("SELECT action, operator, time_utc, old_json, new_json, comment "
                                    "FROM marker_history WHERE marker_id = ? ORDER BY id", (row[0],)).fetchall()
        return [HistoryEntry(row[1], action, operator, time_utc, None if old is None else json.loads(old),
                             json.loads(new), comment) for action, operator, time_utc, old, new, comment in rows]

    # ------------------------------------------------------------------------------------- coverage

    def _time(self, time_s: float | None, what: str) -> float:
        """``time_s`` (now when None): finite, positive, not beyond the clock's skew; InputError otherwise."""
        now_s = self.clock()
        if time_s is None:
            return now_s
        if isinstance(time_s, bool) or not (isinstance(time_s, int | float) and math.isfinite(time_s) and time_s > 0):
            raise InputError(f"{what}: time {time_s!r} is not a positive finite number of UNIX seconds")
        if time_s > now_s + self.future_skew_s:
            raise InputError(f"{what}: time {utc_text(time_s)} is {time_s - now_s:.1f} s in the future")
        return float(time_s)

    def record_coverage(self, footprint_m: np.ndarray | shapely.Polygon, ground_sample_distance_m: float,
                        camera: str, time_s: float | None = None) -> int:
        """Record that ``camera`` saw the ground inside ``footprint_m`` (a site-frame polygon: vertices (k, 2) or
        a shapely polygon) at ``ground_sample_distance_m`` metres per pixel, at ``time_s`` (UNIX; now when None).
        Returns the record's id; InputError (nothing stored) for an invalid polygon, GSD, camera name or time."""
        try:
            footprint = (footprint_m if isinstance(footprint_m, shapely.Polygon)
                         else shapely.Polygon(np.asarray(footprint_m, dtype=float)[:, :2]))
        except (TypeError, ValueError, IndexError, GEOSException):
            raise InputError("coverage footprint: expected a polygon of [x, y] vertices in metres") from None
        vertices_m = shapely.get_coordinates(footprint)
        if not (np.all(np.isfinite(vertices_m)) and np.all(np.abs(vertices_m) <= limits.SITE_EXTENT_M)):
            raise InputError(f"coverage footprint: every vertex must be finite and within {limits.COORDINATE_M}")
        if footprint.is_empty or not footprint.is_valid or footprint.area <= 0:
            reason = "empty" if footprint.is_empty else shapely.is_valid_reason(footprint)
            raise InputError(f"coverage footprint: not a valid polygon ({reason})")
        gsd_m = validate.finite(ground_sample_distance_m, "ground sample distance", GROUND_SAMPLE_DISTANCE_M)
        camera = validate.name(camera, "coverage", "camera")
        time_s = self._time(time_s, "coverage")
        wkt = shapely.to_wkt(shapely.normalize(footprint), rounding_precision=WKT_DECIMALS)
        with self._transaction() as db:
            cursor = db.execute("INSERT INTO coverage (footprint_wkt, ground_sample_distance_m, camera, time_s) "
                                "VALUES (?, ?, ?, ?)", (wkt, gsd_m, camera, time_s))
            return int(cursor.lastrowid)

    def coverage(self) -> list[CoverageRecord]:
        """Every coverage record, oldest first."""
        rows = self._read("SELECT id, footprint_wkt, ground_sample_distance_m, camera, time_s "
                          "FROM coverage ORDER BY id")
        return [CoverageRecord(record_id, shapely.from_wkt(wkt), gsd_m, camera, time_s)
                for record_id, wkt, gsd_m, camera, time_s in rows]

    # ------------------------------------------------------------------------------------- daughter robots

    def register_robot(self, robot_id: str, note: str = "") -> None:
        """Register a daughter robot: its points and reports are kept from now on. InputError for a bad name or
        note; Refusal if it is registered already."""
        robot_id = validate.name(robot_id, "", "daughter robot id")
        note = _text(note, "robot note")
        with self._transaction() as db:
            if db.execute("SELECT 1 FROM robot WHERE id = ?", (robot_id,)).fetchone():
                raise Refusal(f"daughter robot {robot_id!r} is registered already")
            db.execute("INSERT INTO robot VALUES (?, ?, ?)", (robot_id, note, utc_text(self.clock())))

    def robots(self) -> list[str]:
        """The registered daughter robots, in the order they were registered."""
        return [row[0] for row in self._read("SELECT id FROM robot ORDER BY rowid")]

    def _drop(self, db: sqlite3.Connection, reason: str, detail: str) -> Dropped:
        db.execute("INSERT INTO dropped VALUES (?, 1, ?, ?) ON CONFLICT (reason) DO UPDATE SET count = count + 1, "
                   "last_utc = excluded.last_utc, last_detail = excluded.last_detail",
                   (reason, utc_text(self.clock()), detail))
        return Dropped(reason, detail)

    def _robot_problem(self, db: sqlite3.Connection, robot_id: Any, time_s: Any) -> Dropped | None:
        """Why a report of ``robot_id`` at ``time_s`` cannot be kept (counted), or None."""
        if not isinstance(robot_id, str) or not db.execute("SELECT 1 FROM robot WHERE id = ?", (robot_id,)).fetchone():
            known = ", ".join(row[0] for row in db.execute("SELECT id FROM robot ORDER BY rowid")) or "none"
            return self._drop(db, "unknown_robot", f"robot {robot_id!r} is not registered (registered: {known})")
        if isinstance(time_s, bool) or not isinstance(time_s, int | float) or not (
                math.isfinite(time_s) and time_s > 0):
            return self._drop(db, "bad_time", f"robot {robot_id}: time {time_s!r} is not a positive finite "
                                              "number of UNIX seconds")
        ahead_s = time_s - self.clock()
        if ahead_s > self.future_skew_s:
            return self._drop(db, "future_time", f"robot {robot_id}: time {utc_text(time_s)} is {ahead_s:.1f} s "
                                                 f"ahead of this laptop's clock (more than {self.future_skew_s:g} s)")
        return None

    def count_drop(self, reason: str, detail: str) -> Dropped:
        """Count a report dropped before it reached the store (one of ``DROP_REASONS``: the coordinator's link
        counts what it cannot decode, verify or place); ``detail`` is kept as the reason's last."""
        if reason not in DROP_REASONS:
            raise ValueError(f"drop reason {reason!r} is not one of {', '.join(DROP_REASONS)}")
        with self._transaction() as db:
            return self._drop(db, reason, str(detail)[:MAX_TEXT_CHARS])

    def check_report(self, robot_id: str, time_s: float) -> Dropped | None:
        """Why a report of ``robot_id`` at ``time_s`` would be dropped (counted, as ``record_track_point`` counts
        it), or None: an unregistered robot, a time not finite or not positive, or too far in the future."""
        with self._transaction() as db:
            return self._robot_problem(db, robot_id, time_s)

    def record_track_point(self, robot_id: str, time_s: float, x_m: float, y_m: float,
                           heading_rad: float | None = None, source: str = "odometry") -> Dropped | None:
        """Keep one position of a daughter robot (site frame, UNIX time): None when stored, else why it was
        dropped (also counted in the store): an unregistered robot, a time not finite or not positive, more than
        ``future_skew_s`` ahead of this clock or not after the robot's last point, a coordinate outside the
        site extent, a heading that is not finite, a source that is not a name."""
        with self._transaction() as db:
            problem = self._robot_problem(db, robot_id, time_s)
            if problem:
                return problem
            values = (x_m, y_m, 0.0 if heading_rad is None else heading_rad)
            if any(isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) for v in values) or (
                    not all(limits.COORDINATE_M.contains(v) for v in (x_m, y_m))):
                return self._drop(db, "bad_value", f"robot {robot_id}: position ({x_m!r}, {y_m!r}) m or heading "
                                                   f"{heading_rad!r} rad not finite, or outside {limits.COORDINATE_M}")
            if not isinstance(source, str) or not re.fullmatch(r"[A-Za-z0-9_.-]{1,40}", source):
                return self._drop(db, "bad_value", f"robot {robot_id}: source {source!r} is not a name")
            last_s = db.execute("SELECT max(time_s) FROM track_point WHERE robot_id = ?", (robot_id,)).fetchone()[0]
            if last_s is not None and time_s <= last_s:
                return self._drop(db, "out_of_order", f"robot {robot_id}: time {utc_text(time_s)} is not after its "
                                                      f"last point's {utc_text(last_s)}")
            db.execute("INSERT INTO track_point (robot_id, time_s, x_m, y_m, heading_rad, source) "
                       "VALUES (?, ?, ?, ?, ?, ?)", (robot_id, float(time_s), float(x_m), float(y_m),
                                                     None if heading_rad is None else float(heading_rad), source))
        return None

    def tracks(self) -> dict[str, list[TrackPoint]]:
        """Each registered robot's track points, oldest first (robots without points included, empty)."""
        found: dict[str, list[TrackPoint]] = {robot_id: [] for robot_id in self.robots()}
        for row in self._read("SELECT robot_id, time_s, x_m, y_m, heading_rad, source FROM track_point "
                              "ORDER BY robot_id, time_s"):
            found[row[0]].append(TrackPoint(*row))
        return found

    def record_survivor_report(self, marker_name: str, text: str, *, operator: str, robot_id: str | None = None,
                               time_s: float | None = None) -> Dropped | None:
        """Link a report (what was found) to a marker: None when stored. With ``robot_id`` (the daughter robot
        that found it) an unregistered robot or a bad time is dropped and counted, as for track points.
        InputError for an unknown marker or bad text; Refusal for a retired marker."""
        text = _text(text, "survivor report", allow_empty=False)
        operator = _text(operator, "operator", allow_empty=False)
        with self._transaction() as db:
            row = self._marker_row(db, marker_name)
            if row[-1]:
                raise Refusal(f"marker {row[1]} is retired: a report goes to an active marker")
            if robot_id is None:
                time_s = self._time(time_s, "survivor report")
            else:
                time_s = self.clock() if time_s is None else time_s
                problem = self._robot_problem(db, robot_id, time_s)
                if problem:
                    return problem
            db.execute("INSERT INTO survivor_report (marker_id, robot_id, time_s, text, operator) "
                       "VALUES (?, ?, ?, ?, ?)", (row[0], robot_id, float(time_s), text, operator))
        return None

    def record_survivor_sighting(self, robot_id: str, time_s: float, position_m: Sequence[float],
                                 text: str) -> Marker | Dropped:
        """A survivor a daughter robot found: a new marker of kind survivor at ``position_m`` (site frame, inside
        the outline) with ``text`` as its note and as a report linked to it, in one transaction; the marker's
        history names the robot. Dropped (and counted) for an unregistered robot, a bad or future time
        (as ``record_track_point``), or a position or text that a marker cannot have (``bad_value``)."""
        try:
            position, text, refused = self._position(position_m), _text(text, "survivor report", allow_empty=False), ""
        except InputError as error:
            position, refused = (0.0, 0.0, 0.0), str(error)
        operator = f"daughter robot {robot_id}"
        now_utc = utc_text(self.clock())
        with self._transaction() as db:
            problem = self._robot_problem(db, robot_id, time_s)
            if problem:
                return problem
            if refused:
                return self._drop(db, "bad_value", f"robot {robot_id}: survivor sighting refused: {refused}")
            marker_id, marker = self._insert_marker(db, "survivor", position, text, operator, now_utc)
            db.execute("INSERT INTO survivor_report (marker_id, robot_id, time_s, text, operator) "
                       "VALUES (?, ?, ?, ?, ?)", (marker_id, robot_id, float(time_s), text, operator))
        return marker

    def survivor_reports(self) -> list[SurvivorReport]:
        """Every survivor report, oldest first."""
        rows = self._read("SELECT marker.name, robot_id, time_s, text, operator FROM survivor_report "
                          "JOIN marker ON marker.id = marker_id ORDER BY survivor_report.id")
        return [SurvivorReport(*row) for row in rows]

    def drop_counts(self) -> dict[str, int]:
        """How many points and reports were dropped, by reason (every reason listed, 0 when none)."""
        counts = dict.fromkeys(DROP_REASONS, 0)
        counts.update(dict(self._read("SELECT reason, count FROM dropped")))
        return counts

    def last_drops(self) -> dict[str, tuple[str, str]]:
        """The last drop of each reason seen: (time UTC, detail)."""
        return {reason: (last_utc, detail)
                for reason, last_utc, detail in self._read("SELECT reason, last_utc, last_detail FROM dropped")}

