"""NMEA 0183 GNSS receiver: sentence parser (GGA, RMC) and a fix reader over any pyserial URL.

Pure and self-contained (imports nothing of RDCR), so a truck agent and the coordinator's laptop
use the same code. The receiver sits on a pole top; ``GnssReader("/dev/ttyUSB0")`` in the field,
a pseudo-terminal from ``hil.gps`` in tests, or any ``serial.serial_for_url`` URL.

Heights: GGA's altitude is above mean sea level (the geoid); ``GgaFix.ellipsoidal_height_m`` adds the
geoid separation to give the WGS-84 ellipsoidal height the site frame uses. Angles are degrees at this
edge (NMEA's ddmm.mmmm converted), lengths metres, speeds m/s, times seconds.
"""

from __future__ import annotations

import datetime as dt
import math
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field

import serial

from firmware_host.errors import TruckError

FIX_QUALITY_NAMES = {
    0: "invalid",
    1: "GPS",
    2: "DGPS",
    3: "PPS",
    4: "RTK fixed",
    5: "RTK float",
    6: "estimated",
    7: "manual",
    8: "simulation",
}
RTK_FIXED = 4
KNOT_MPS = 1852.0 / 3600.0
DEFAULT_BAUDRATE = 115200
# WGS-84 radii of curvature for the spread of averaged fixes (metres per radian).
_A_M = 6378137.0
_E2 = 6.69437999014e-3
_SECONDS_PER_DAY = 86400.0


class NmeaError(TruckError, ValueError):
    """A sentence that is malformed or fails its checksum."""


class GnssError(TruckError, RuntimeError):
    """The receiver did not deliver what was asked (no port, no fix of that quality in time, stale data)."""


class GnssPortError(GnssError):
    """The receiver's port cannot be opened (wrong path or URL, no permission, unplugged)."""


def quality_name(quality: int) -> str:
    """The GGA fix-quality code with its name, e.g. ``4 (RTK fixed)``."""
    return f"{quality} ({FIX_QUALITY_NAMES.get(quality, 'unknown')})"


@dataclass(frozen=True)
class GgaFix:
    """A GGA sentence: position fix and its quality."""

    talker: str
    time_of_day_s: float  # UTC seconds since midnight
    latitude_deg: float
    longitude_deg: float
    quality: int
    satellites: int
    hdop: float | None
    altitude_msl_m: float
    geoid_separation_m: float
    differential_age_s: float | None
    station_id: str

    @property
    def ellipsoidal_height_m(self) -> float:
        """WGS-84 ellipsoidal height: altitude above mean sea level plus the geoid separation."""
        return self.altitude_msl_m + self.geoid_separation_m


@dataclass(frozen=True)
class RmcFix:
    """An RMC sentence: position, speed and course over ground, date."""

    talker: str
    time_of_day_s: float
    valid: bool
    latitude_deg: float | None
    longitude_deg: float | None
    speed_mps: float | None
    course_deg: float | None  # clockwise from true north
    date: dt.date | None


def checksum(body: str) -> int:
    """XOR of the characters between ``$`` and ``*``."""
    value = 0
    for char in body.encode("ascii"):
        value ^= char
    return value


def _float(text: str, what: str, sentence: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise NmeaError(f"{sentence}: {what}: not a number: {text!r}") from None
    if not math.isfinite(value):
        raise NmeaError(f"{sentence}: {what}: not a finite number: {text!r}")
    return value


def _optional_float(text: str, what: str, sentence: str) -> float | None:
    return None if text == "" else _float(text, what, sentence)


def _time_of_day(text: str, sentence: str) -> float:
    if len(text) < 6 or not text[:6].isdigit():
        raise NmeaError(f"{sentence}: time: expected hhmmss.ss, got {text!r}")
    hours, minutes, seconds = int(text[:2]), int(text[2:4]), _float(text[4:], "time", sentence)
    if hours > 23 or minutes > 59 or seconds >= 61:
        raise NmeaError(f"{sentence}: time: out of range: {text!r}")
    return hours * 3600.0 + minutes * 60.0 + seconds


def _angle(value: str, hemisphere: str, degree_digits: int, positive: str, negative: str, sentence: str) -> float:
    what = "latitude" if degree_digits == 2 else "longitude"
    if hemisphere not in (positive, negative):
        raise NmeaError(f"{sentence}: {what}: hemisphere must be {positive} or {negative}, got {hemisphere!r}")
    if len(value) < degree_digits + 2 or not value[:degree_digits].isdigit():
        raise NmeaError(f"{sentence}: {what}: expected {'d' * degree_digits}mm.mmmm, got {value!r}")
    degrees = int(value[:degree_digits])
    minutes = _float(value[degree_digits:], what, sentence)
    if minutes >= 60.0 or degrees > (90 if degree_digits == 2 else 180):
        raise NmeaError(f"{sentence}: {what}: out of range: {value!r}")
    angle = degrees + minutes / 60.0
    return -angle if hemisphere == negative else angle


def split_sentence(line: str | bytes) -> list[str]:
    """The fields of one checked sentence (``$`` and checksum stripped); NmeaError when malformed."""
    if isinstance(line, bytes):
        try:
            line = line.decode("ascii")
        except UnicodeDecodeError:
            raise NmeaError(f"not ASCII: {line[:40]!r}") from None
    text = line.strip()
    if not text.startswith("$"):
        raise NmeaError(f"not an NMEA sentence (no '$'): {text[:40]!r}")
    star = text.rfind("*")
    if star < 0 or len(text) - star != 3:
        raise NmeaError(f"no checksum: {text[:40]!r}")
    body, given = text[1:star], text[star + 1 :]
    try:
        expected = int(given, 16)
    except ValueError:
        raise NmeaError(f"checksum is not hexadecimal: {given!r} in {text[:40]!r}") from None
    if checksum(body) != expected:
        raise NmeaError(f"bad checksum: {given} but the sentence sums to {checksum(body):02X}: {text[:40]!r}")
    fields = body.split(",")
    if len(fields[0]) != 5:
        raise NmeaError(f"bad address field {fields[0]!r}")
    return fields


def parse_sentence(line: str | bytes) -> GgaFix | RmcFix | None:
    """A parsed GGA or RMC sentence, None for another (valid) sentence type; NmeaError when malformed."""
    fields = split_sentence(line)
    talker, kind = fields[0][:2], fields[0][2:]
    name = fields[0]
    if kind == "GGA":
        if len(fields) < 15:
            raise NmeaError(f"{name}: expected 15 fields, got {len(fields)}")
        quality = int(_float(fields[6] or "0", "fix quality", name))
        has_position = quality != 0 or bool(fields[2])  # without a fix the position fields are usually empty
        return GgaFix(
            talker=talker,
            time_of_day_s=_time_of_day(fields[1], name) if fields[1] else math.nan,
            latitude_deg=_angle(fields[2], fields[3], 2, "N", "S", name) if has_position else math.nan,
            longitude_deg=_angle(fields[4], fields[5], 3, "E", "W", name) if has_position else math.nan,
            quality=quality,
            satellites=int(_float(fields[7] or "0", "satellites", name)),
            hdop=_optional_float(fields[8], "HDOP", name),
            altitude_msl_m=_float(fields[9], "altitude", name) if has_position else math.nan,
            geoid_separation_m=_float(fields[11] or "0", "geoid separation", name),
            differential_age_s=_optional_float(fields[13], "differential age", name),
            station_id=fields[14],
        )
    if kind == "RMC":
        if len(fields) < 10:
            raise NmeaError(f"{name}: expected at least 10 fields, got {len(fields)}")
        valid = fields[2] == "A"
        date = None
        if fields[9]:
            try:
                date = dt.datetime.strptime(fields[9], "%d%m%y").date()
            except ValueError:
                raise NmeaError(f"{name}: date: expected ddmmyy, got {fields[9]!r}") from None
        has_position = bool(fields[3]) and bool(fields[5])
        speed_knots = _optional_float(fields[7], "speed", name)
        return RmcFix(
            talker=talker,
            time_of_day_s=_time_of_day(fields[1], name),
            valid=valid,
            latitude_deg=_angle(fields[3], fields[4], 2, "N", "S", name) if has_position else None,
            longitude_deg=_angle(fields[5], fields[6], 3, "E", "W", name) if has_position else None,
            speed_mps=None if speed_knots is None else speed_knots * KNOT_MPS,
            course_deg=_optional_float(fields[8], "course", name),
            date=date,
        )
    return None


# ----------------------------------------------------------------------------------------- averaging


@dataclass(frozen=True)
class AveragedFix:
    """The mean of several fixes and their spread (the receiver's short-term noise)."""

    latitude_deg: float
    longitude_deg: float
    ellipsoidal_height_m: float
    count: int
    horizontal_spread_m: float  # RMS distance from the mean
    vertical_spread_m: float  # standard deviation of the height
    qualities: tuple[int, ...]

    @property
    def horizontal_sigma_m(self) -> float:
        """Standard error of the mean horizontal position (per axis), from the spread."""
        return self.horizontal_spread_m / math.sqrt(2.0 * max(self.count - 1, 1))

    @property
    def vertical_sigma_m(self) -> float:
        """Standard error of the mean height, from the spread."""
        return self.vertical_spread_m / math.sqrt(max(self.count - 1, 1))


def average_fixes(fixes: list[GgaFix]) -> AveragedFix:
    """Average fixes (a few centimetres apart at most); spread in metres via the WGS-84 radii of curvature."""
    if not fixes:
        raise GnssError("no fixes to average")
    lat = [f.latitude_deg for f in fixes]
    lon = [f.longitude_deg for f in fixes]
    height = [f.ellipsoidal_height_m for f in fixes]
    mean_lat, mean_lon, mean_h = sum(lat) / len(lat), sum(lon) / len(lon), sum(height) / len(height)
    sin_lat = math.sin(math.radians(mean_lat))
    meridian_m = _A_M * (1 - _E2) / (1 - _E2 * sin_lat**2) ** 1.5
    prime_vertical_m = _A_M / math.sqrt(1 - _E2 * sin_lat**2)
    north = [math.radians(v - mean_lat) * meridian_m for v in lat]
    east = [math.radians(v - mean_lon) * prime_vertical_m * math.cos(math.radians(mean_lat)) for v in lon]
    count = len(fixes)
    horizontal = math.sqrt(sum(n * n + e * e for n, e in zip(north, east, strict=True)) / count)
    vertical = math.sqrt(sum((h - mean_h) ** 2 for h in height) / max(count - 1, 1))
    return AveragedFix(mean_lat, mean_lon, mean_h, count, horizontal, vertical, tuple(f.quality for f in fixes))


# ----------------------------------------------------------------------------------------- reading


@dataclass
class ReadStatistics:
    """What the reader saw besides the accepted fixes (for messages and reports)."""

    sentences: int = 0
    bad_checksums: int = 0
    malformed: int = 0
    rejected_quality: Counter = field(default_factory=Counter)
    stale: int = 0
    last_error: str = ""

    def summary(self) -> str:
        """One line: what was rejected and why."""
        parts = [f"{self.sentences} sentence(s)"]
        if self.bad_checksums:
            parts.append(f"{self.bad_checksums} with a bad checksum")
        if self.malformed:
            parts.append(f"{self.malformed} malformed")
        for quality, count in sorted(self.rejected_quality.items()):
            parts.append(f"{count} fix(es) of quality {quality_name(quality)}")
        if self.stale:
            parts.append(f"{self.stale} stale fix(es)")
        return ", ".join(parts)


class GnssReader:
    """Reads GGA fixes from a receiver on a pyserial URL (device path, pseudo-terminal, ``socket://``...)."""

    def __init__(self, url: str, *, baudrate: int = DEFAULT_BAUDRATE, poll_s: float = 0.05) -> None:
        try:
            self._port = serial.serial_for_url(url, baudrate=baudrate, timeout=poll_s)
        except (serial.SerialException, ValueError, OSError) as error:
            raise GnssPortError(f"cannot open GNSS receiver at {url}: {error}") from None
        self.url = url
        self._buffer = b""
        self.last_rmc: RmcFix | None = None

    def close(self) -> None:
        """Close the port."""
        self._port.close()

    def __enter__(self) -> GnssReader:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def _lines(self, deadline: float) -> Iterator[bytes]:
        while time.monotonic() < deadline:
            try:
                chunk = self._port.read(max(1, self._port.in_waiting))
            except (serial.SerialException, OSError) as error:
                raise GnssError(f"GNSS receiver at {self.url}: read failed: {error}") from None
            self._buffer += chunk
            while b"\n" in self._buffer:
                line, self._buffer = self._buffer.split(b"\n", 1)
                if line.strip():
                    yield line
            if len(self._buffer) > 4096:  # no line ending: noise or a wrong baud rate
                self._buffer = b""

    def read_fixes(
        self,
        count: int,
        *,
        qualities: frozenset[int] = frozenset({RTK_FIXED}),
        timeout_s: float = 30.0,
        max_differential_age_s: float | None = 30.0,
        max_clock_offset_s: float | None = None,
    ) -> tuple[list[GgaFix], ReadStatistics]:
        """Collect ``count`` GGA fixes of an accepted quality, newer than the one before.

        Rejected: bad checksums and malformed sentences, other qualities, stale fixes (time not
        advancing, differential corrections older than ``max_differential_age_s``, or, if given, a fix
        time more than ``max_clock_offset_s`` from this computer's UTC clock). Raises GnssError with
        a summary of what was seen when ``timeout_s`` passes first.
        """
        if count < 1:
            raise ValueError(f"count must be >= 1, got {count}")
        stats = ReadStatistics()
        fixes: list[GgaFix] = []
        previous_time: float | None = None
        deadline = time.monotonic() + timeout_s
        for line in self._lines(deadline):
            stats.sentences += 1
            try:
                sentence = parse_sentence(line)
            except NmeaError as error:
                if "checksum" in str(error):
                    stats.bad_checksums += 1
                else:
                    stats.malformed += 1
                stats.last_error = str(error)
                continue
            if isinstance(sentence, RmcFix):
                self.last_rmc = sentence
                continue
            if not isinstance(sentence, GgaFix):
                continue
            if sentence.quality not in qualities:
                stats.rejected_quality[sentence.quality] += 1
                continue
            if _is_stale(sentence, previous_time, max_differential_age_s, max_clock_offset_s):
                stats.stale += 1
                stats.last_error = f"stale fix at {_clock(sentence.time_of_day_s)}"
                continue
            previous_time = sentence.time_of_day_s
            fixes.append(sentence)
            if len(fixes) == count:
                return fixes, stats
        wanted = " or ".join(quality_name(q) for q in sorted(qualities))
        raise GnssError(
            f"GNSS receiver at {self.url}: {len(fixes)} of {count} fix(es) of quality {wanted} within "
            f"{timeout_s:g} s ({stats.summary()})" + (f"; last problem: {stats.last_error}" if stats.last_error else "")
        )


def _clock(seconds: float) -> str:
    hours, rest = divmod(seconds, 3600.0)
    minutes, secs = divmod(rest, 60.0)
    return f"{int(hours):02d}:{int(minutes):02d}:{secs:05.2f} UTC"


def _is_stale(
    fix: GgaFix, previous_time: float | None, max_differential_age_s: float | None, max_clock_offset_s: float | None
) -> bool:
    if previous_time is not None:
        step = (fix.time_of_day_s - previous_time) % _SECONDS_PER_DAY  # across midnight
        if step == 0.0 or step > _SECONDS_PER_DAY / 2:
            return True
    if (
        max_differential_age_s is not None
        and fix.quality in (2, 4, 5)
        and fix.differential_age_s is not None
        and fix.differential_age_s > max_differential_age_s
    ):
        return True
    if max_clock_offset_s is not None:
        now = dt.datetime.now(dt.UTC)
        now_s = now.hour * 3600.0 + now.minute * 60.0 + now.second + now.microsecond * 1e-6
        offset = (fix.time_of_day_s - now_s + _SECONDS_PER_DAY / 2) % _SECONDS_PER_DAY - _SECONDS_PER_DAY / 2
        if abs(offset) > max_clock_offset_s:
            return True
    return False


def measure_position(
    url: str,
    count: int,
    *,
    qualities: frozenset[int] = frozenset({RTK_FIXED}),
    timeout_s: float = 30.0,
    max_differential_age_s: float | None = 30.0,
    baudrate: int = DEFAULT_BAUDRATE,
) -> tuple[AveragedFix, ReadStatistics]:
    """Open the receiver, average ``count`` accepted fixes, close: what a pole-top survey needs.

    Raises GnssError (port, timeout, quality, staleness) with a message naming the port and the cause.
    """
    with GnssReader(url, baudrate=baudrate) as reader:
        fixes, stats = reader.read_fixes(
            count, qualities=qualities, timeout_s=timeout_s, max_differential_age_s=max_differential_age_s
        )
    return average_fixes(fixes), stats
