"""An NMEA 0183 GNSS receiver emulator on a pseudo-terminal (GGA, optionally RMC), with faults.

The emulator owns a pty and writes sentences on the leader side at the configured rate; a reader opens
the follower path (``port_path``) with pyserial exactly like a USB receiver. Position, noise, fix
quality, rate and faults (bad checksums, loss of fix, a frozen receiver repeating a stale fix) are
configurable. It runs in a thread (``GpsEmulator(...).start()``) or as its own process::

    python -m hil.gps --lat 46.948 --lon 7.4474 --height 600.0 --quality 4 --rate-hz 10

which prints the port path on its first stdout line and runs until SIGTERM or SIGINT. When nobody
reads the pty the sentences are dropped, as a receiver's would be; pyserial flushes input on open, so a
reader only sees sentences written after it opened the port.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import errno
import os
import signal
import sys
import threading
import time
import tty
from dataclasses import dataclass

import numpy as np

from coordinator.model.geodesy import LocalFrame


@dataclass(frozen=True)
class GpsConfig:
    """What the emulated receiver reports and how it misbehaves."""

    latitude_deg: float
    longitude_deg: float
    height_m: float  # WGS-84 ellipsoidal height of the antenna
    geoid_separation_m: float = 47.5  # GGA altitude = height - separation
    noise_m: float = 0.0  # 1-sigma horizontal noise per axis
    vertical_noise_m: float | None = None  # default: twice the horizontal noise
    quality: int = 4
    satellites: int = 16
    hdop: float = 0.6
    differential_age_s: float = 1.0
    rate_hz: float = 10.0
    talker: str = "GN"
    rmc: bool = True
    bad_checksum_every: int = 0  # every Nth sentence carries a wrong checksum (0: never)
    lose_fix_after_s: float | None = None  # quality 0, empty position, from then on
    stale_after_s: float | None = None  # the receiver freezes: the same fix and time repeat
    seed: int | None = None


def nmea_checksum(body: str) -> str:
    """The two-hex-digit XOR checksum of the text between ``$`` and ``*``."""
    value = 0
    for char in body.encode("ascii"):
        value ^= char
    return f"{value:02X}"


def _angle(value_deg: float, degree_digits: int, positive: str, negative: str) -> tuple[str, str]:
    hemisphere = positive if value_deg >= 0 else negative
    value = abs(value_deg)
    degrees = int(value)
    minutes = (value - degrees) * 60.0
    if round(minutes, 7) >= 60.0:
        degrees, minutes = degrees + 1, 0.0
    return f"{degrees:0{degree_digits}d}{minutes:010.7f}", hemisphere


def _time_text(time_of_day_s: float) -> str:
    hours, rest = divmod(time_of_day_s, 3600.0)
    minutes, seconds = divmod(rest, 60.0)
    return f"{int(hours):02d}{int(minutes):02d}{seconds:05.2f}"


def sentence(body: str, corrupt: bool = False) -> str:
    """``$body*CS\\r\\n``, with a deliberately wrong checksum when ``corrupt``."""
    checksum = nmea_checksum(body)
    if corrupt:
        checksum = f"{int(checksum, 16) ^ 0x5A:02X}"
    return f"${body}*{checksum}\r\n"


def gga_body(
    config: GpsConfig, time_of_day_s: float, latitude_deg: float, longitude_deg: float, height_m: float, quality: int
) -> str:
    """The GGA fields for one fix (empty position without a fix)."""
    if quality == 0:
        return f"{config.talker}GGA,{_time_text(time_of_day_s)},,,,,0,00,,,M,,M,,"
    lat, ns = _angle(latitude_deg, 2, "N", "S")
    lon, ew = _angle(longitude_deg, 3, "E", "W")
    altitude = height_m - config.geoid_separation_m
    age = f"{config.differential_age_s:.1f}" if quality in (2, 4, 5) else ""
    station = "0001" if quality in (2, 4, 5) else ""
    return (
        f"{config.talker}GGA,{_time_text(time_of_day_s)},{lat},{ns},{lon},{ew},{quality},{config.satellites:02d},"
        f"{config.hdop:.1f},{altitude:.4f},M,{config.geoid_separation_m:.4f},M,{age},{station}"
    )


def rmc_body(config: GpsConfig, when: dt.datetime, latitude_deg: float, longitude_deg: float, valid: bool) -> str:
    """The RMC fields (stationary receiver: speed 0, no course)."""
    time_text = _time_text(when.hour * 3600.0 + when.minute * 60.0 + when.second + when.microsecond * 1e-6)
    if not valid:
        return f"{config.talker}RMC,{time_text},V,,,,,,,{when:%d%m%y},,,N"
    lat, ns = _angle(latitude_deg, 2, "N", "S")
    lon, ew = _angle(longitude_deg, 3, "E", "W")
    return f"{config.talker}RMC,{time_text},A,{lat},{ns},{lon},{ew},0.00,,{when:%d%m%y},,,R"


class GpsEmulator:
    """An emulated receiver writing NMEA on a fresh pseudo-terminal; ``port_path`` is what a reader opens."""

    def __init__(self, config: GpsConfig) -> None:
        if config.rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {config.rate_hz}")
        self.config = config
        self._leader, self._follower = os.openpty()
        tty.setraw(self._follower)  # keep the follower open: no EIO while no reader is attached
        os.set_blocking(self._leader, False)
        self.port_path = os.ttyname(self._follower)
        self._frame = LocalFrame(config.latitude_deg, config.longitude_deg, config.height_m)
        self._rng = np.random.default_rng(config.seed)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._count = 0
        self._started = 0.0
        self._frozen: list[str] | None = None
        self.sentences_written = 0

    def _write(self, text: str) -> None:
        try:
            os.write(self._leader, text.encode("ascii"))
            self.sentences_written += 1
        except OSError as error:
            if error.errno not in (errno.EAGAIN, errno.EIO):
                raise

    def _next_sentences(self, now: dt.datetime, elapsed_s: float) -> list[str]:
        config = self.config
        if config.stale_after_s is not None and elapsed_s >= config.stale_after_s and self._frozen is not None:
            return self._frozen
        quality = 0 if config.lose_fix_after_s is not None and elapsed_s >= config.lose_fix_after_s else config.quality
        vertical = 2.0 * config.noise_m if config.vertical_noise_m is None else config.vertical_noise_m
        offset = self._rng.normal(0.0, 1.0, 3) * np.array([config.noise_m, config.noise_m, vertical])
        lat, lon, height = (float(v) for v in self._frame.to_geodetic(offset))
        epoch = 1.0 / config.rate_hz
        seconds = now.hour * 3600.0 + now.minute * 60.0 + now.second + now.microsecond * 1e-6
        time_of_day = round(seconds / epoch) * epoch % 86400.0
        bodies = [gga_body(config, time_of_day, lat, lon, height, quality)]
        if config.rmc:
            bodies.append(rmc_body(config, now, lat, lon, quality != 0))
        texts = []
        for body in bodies:
            self._count += 1
            corrupt = config.bad_checksum_every > 0 and self._count % config.bad_checksum_every == 0
            texts.append(sentence(body, corrupt))
        self._frozen = texts
        return texts

    def emit_once(self) -> None:
        """Write one epoch's sentences now."""
        elapsed = time.monotonic() - self._started
        for text in self._next_sentences(dt.datetime.now(dt.UTC), elapsed):
            self._write(text)

    def run(self) -> None:
        """Emit at the configured rate until ``stop()``."""
        period = 1.0 / self.config.rate_hz
        self._started = time.monotonic()
        next_time = self._started
        while not self._stop.is_set():
            self.emit_once()
            next_time += period
            self._stop.wait(max(0.0, next_time - time.monotonic()))

    def start(self) -> GpsEmulator:
        """Run in a daemon thread; returns self."""
        self._thread = threading.Thread(target=self.run, name=f"gps-emulator {self.port_path}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop emitting and close the pty."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for fd in (self._leader, self._follower):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> GpsEmulator:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()


def _parse_args(argv: list[str] | None) -> GpsConfig:
    parser = argparse.ArgumentParser(prog="python -m hil.gps", description="NMEA GNSS receiver emulator on a pty")
    parser.add_argument("--lat", type=float, required=True, help="latitude, degrees (WGS-84)")
    parser.add_argument("--lon", type=float, required=True, help="longitude, degrees")
    parser.add_argument("--height", type=float, required=True, help="ellipsoidal height of the antenna, m")
    parser.add_argument("--geoid-separation", type=float, default=47.5, help="geoid separation, m")
    parser.add_argument("--noise-m", type=float, default=0.0, help="1-sigma horizontal noise per axis, m")
    parser.add_argument("--vertical-noise-m", type=float, default=None, help="1-sigma vertical noise, m")
    parser.add_argument("--quality", type=int, default=4, help="GGA fix quality (4 RTK fixed, 5 float, 1 GPS)")
    parser.add_argument("--rate-hz", type=float, default=10.0)
    parser.add_argument("--no-rmc", action="store_true", help="emit GGA only")
    parser.add_argument("--bad-checksum-every", type=int, default=0, help="corrupt every Nth sentence")
    parser.add_argument("--lose-fix-after-s", type=float, default=None)
    parser.add_argument("--stale-after-s", type=float, default=None, help="freeze (repeat the same fix) after")
    parser.add_argument("--seed", type=int, default=None)
    args = parser.parse_args(argv)
    return GpsConfig(
        latitude_deg=args.lat, longitude_deg=args.lon, height_m=args.height,
        geoid_separation_m=args.geoid_separation, noise_m=args.noise_m, vertical_noise_m=args.vertical_noise_m,
        quality=args.quality, rate_hz=args.rate_hz, rmc=not args.no_rmc, bad_checksum_every=args.bad_checksum_every,
        lose_fix_after_s=args.lose_fix_after_s, stale_after_s=args.stale_after_s, seed=args.seed,
    )


def main(argv: list[str] | None = None) -> None:
    """Run the emulator as a process: print the port path, emit until SIGTERM/SIGINT."""
    emulator = GpsEmulator(_parse_args(argv))
    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: stop.set())
    emulator.start()
    print(emulator.port_path, flush=True)
    stop.wait()
    emulator.stop()
    sys.exit(0)


if __name__ == "__main__":
    main()
