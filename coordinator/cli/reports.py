"""Report files the CLI writes beside a calibrated robot file: JSON and text, with a UTC time stamp."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path
from typing import Any


def write_reports(json_path: Path, text_path: Path, payload: dict[str, Any], text: str) -> None:
    """Write ``payload`` as JSON (NaN refused) and ``text`` beside it."""
    json_path.write_text(json.dumps(payload, indent=2, allow_nan=False) + "\n")
    text_path.write_text(text + "\n")


def utc_stamp() -> str:
    """Now in UTC, ISO 8601 to the second (the time stamp in a report's header)."""
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
