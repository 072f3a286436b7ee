"""NMEA parsing and the fix reader, against the GNSS emulator on a pseudo-terminal (in a thread)."""

from __future__ import annotations

import datetime as dt
import math

import pytest

from firmware_host.gnss import (
    GgaFix,
    GnssError,
    GnssPortError,
    GnssReader,
    NmeaError,
    RmcFix,
    average_fixes,
    checksum,
    measure_position,
    parse_sentence,
)
from hil.gps import GpsConfig, GpsEmulator, gga_body, sentence

# The classic examples of the NMEA 0183 reference.
GGA = "$GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*47"
RMC = "$GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,230394,003.1,W*6A"


def test_parse_reference_gga() -> None:
    fix = parse_sentence(GGA)
    assert isinstance(fix, GgaFix)
    assert fix.talker == "GP"
    assert fix.time_of_day_s == 12 * 3600 + 35 * 60 + 19
    assert fix.latitude_deg == pytest.approx(48 + 7.038 / 60)
    assert fix.longitude_deg == pytest.approx(11 + 31.0 / 60)
    assert (fix.quality, fix.satellites, fix.hdop) == (1, 8, 0.9)
    assert fix.altitude_msl_m == 545.4
    assert fix.ellipsoidal_height_m == pytest.approx(545.4 + 46.9)  # MSL + geoid separation
    assert fix.differential_age_s is None


def test_parse_reference_rmc() -> None:
    fix = parse_sentence(RMC.encode())
    assert isinstance(fix, RmcFix)
    assert fix.valid and fix.course_deg == 84.4
    assert fix.speed_mps == pytest.approx(22.4 * 1852 / 3600)
    assert fix.date == dt.date(1994, 3, 23)


def test_southern_western_hemispheres_and_other_sentences() -> None:
    body = "GNGGA,000001.00,3351.0000000,S,15112.0000000,W,4,12,0.6,10.0,M,-20.5,M,1.0,0001"
    fix = parse_sentence(sentence(body))
    assert fix.latitude_deg == pytest.approx(-(33 + 51 / 60))
    assert fix.longitude_deg == pytest.approx(-(151 + 12 / 60))
    assert fix.ellipsoidal_height_m == pytest.approx(-10.5)
    assert fix.differential_age_s == 1.0
    assert parse_sentence(sentence("GPGSV,1,1,00")) is None


@pytest.mark.parametrize(
    ("line", "message"),
    [
        (GGA[:-2] + "48", "bad checksum"),
        (GGA.replace("*47", ""), "no checksum"),
        ("GPGGA,1*00", r"no '\$'"),
        (sentence("GPGGA,123519,4807.038,N,01131.000,E,1"), "expected 15 fields"),
        (sentence("GPGGA,123519,4807.038,Q,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"), "hemisphere"),
        (sentence("GPGGA,123519,4867.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"), "out of range"),
        (sentence("GPGGA,253519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"), "time: out of range"),
        (sentence("GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,nan,M,46.9,M,,"), "altitude"),
        (b"$GPGGA,\xff*00", "not ASCII"),
    ],
)
def test_malformed_sentences_are_named(line: str | bytes, message: str) -> None:
    with pytest.raises(NmeaError, match=message):
        parse_sentence(line)


def test_no_fix_gga_has_no_position() -> None:
    fix = parse_sentence(sentence(gga_body(GpsConfig(46.9, 7.4, 600.0), 3600.0, 46.9, 7.4, 600.0, 0)))
    assert fix.quality == 0 and math.isnan(fix.latitude_deg)


def test_checksum_matches_emulator() -> None:
    assert f"{checksum(GGA[1:-3]):02X}" == "47"


def _emulator(**kw: object) -> GpsEmulator:
    return GpsEmulator(GpsConfig(46.948, 7.4474, 600.0, rate_hz=25.0, seed=7, **kw))


@pytest.mark.timeout(30)
def test_reader_averages_rtk_fixes_and_counts_bad_checksums() -> None:
    with _emulator(noise_m=0.01, bad_checksum_every=4) as emulator, GnssReader(emulator.port_path) as reader:
        fixes, stats = reader.read_fixes(12, timeout_s=10.0)
        assert len(fixes) == 12 and all(f.quality == 4 for f in fixes)
        assert stats.bad_checksums >= 3
        times = [f.time_of_day_s for f in fixes]
        assert times == sorted(times) and len(set(times)) == len(times)
        average = average_fixes(fixes)
        assert average.ellipsoidal_height_m == pytest.approx(600.0, abs=0.03)
        assert average.latitude_deg == pytest.approx(46.948, abs=1e-6)
        assert 0.002 < average.horizontal_spread_m < 0.04
        assert reader.last_rmc is not None and reader.last_rmc.valid


@pytest.mark.timeout(30)
def test_reader_rejects_other_qualities_with_a_summary() -> None:
    with _emulator(quality=5) as emulator, GnssReader(emulator.port_path) as reader:
        with pytest.raises(GnssError, match=r"0 of 3 fix\(es\) of quality 4 \(RTK fixed\).*quality 5 \(RTK float\)"):
            reader.read_fixes(3, timeout_s=1.5)
        fixes, _ = reader.read_fixes(2, qualities=frozenset({4, 5}), timeout_s=5.0)
        assert {f.quality for f in fixes} == {5}


@pytest.mark.timeout(30)
def test_reader_rejects_stale_and_lost_fixes() -> None:
    with (
        _emulator(stale_after_s=0.0) as emulator,
        GnssReader(emulator.port_path) as reader,
        pytest.raises(GnssError, match=r"stale fix"),
    ):
        reader.read_fixes(3, timeout_s=1.5)
    with (
        _emulator(lose_fix_after_s=0.0) as emulator,
        GnssReader(emulator.port_path) as reader,
        pytest.raises(GnssError, match=r"quality 0 \(invalid\)"),
    ):
        reader.read_fixes(1, timeout_s=1.5)


def test_reader_cannot_open() -> None:
    with pytest.raises(GnssPortError, match="cannot open GNSS receiver at /nonexistent/tty"):
        GnssReader("/nonexistent/tty")


@pytest.mark.timeout(30)
def test_measure_position_averages() -> None:
    with _emulator(noise_m=0.005) as emulator:
        fix, stats = measure_position(emulator.port_path, 5, timeout_s=10.0)
    assert fix.count == 5 and fix.qualities == (4, 4, 4, 4, 4) and stats.sentences >= 5


def test_average_needs_fixes() -> None:
    with pytest.raises(GnssError, match="no fixes"):
        average_fixes([])
