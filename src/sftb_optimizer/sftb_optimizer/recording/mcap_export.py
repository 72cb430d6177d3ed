"""``sftb-mcap export``: a recording as one table per topic, for pandas and MATLAB users.

Each topic becomes one CSV or Parquet file (``<topic with / as __>.csv|parquet``) with one
row per message and one column per field, nested fields flattened with dots
(``header.stamp.sec``), array elements indexed (``sensitivity_values[2]``). The first two
columns are the message's ``log_time_ns`` and ``publish_time_ns``. A column's unit, where the
message definition states one (a ``[unit]`` comment, e.g. ``float64 error_pa  # ... [Pa]``;
``builtin_interfaces/Time``: ``sec`` [s], ``nanosec`` [ns]; ``sensor_msgs/FluidPressure``:
[Pa] and [Pa^2]), is written in the header as ``name [unit]``. Floats are written with
``repr`` (shortest text that reads back to the same double), so a CSV round-trips exactly.
"""

from __future__ import annotations

import csv
import math
import os
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from sftb_optimizer.recording.mcap_format import DELIMITER, McapFormatError
from sftb_optimizer.recording.mcap_read import read_messages

__all__ = ["FORMATS", "export", "field_units", "flatten"]

FORMATS = ("csv", "parquet")
_UNIT = re.compile(r"\[([^\]]+)\]")
# Units the upstream definitions state in words, not in brackets.
_KNOWN_UNITS = {
    ("builtin_interfaces/Time", "sec"): "s",
    ("builtin_interfaces/Time", "nanosec"): "ns",
    ("sensor_msgs/FluidPressure", "fluid_pressure"): "Pa",
    ("sensor_msgs/FluidPressure", "variance"): "Pa^2",
}


def field_units(schema_name: str, schema_text: str) -> dict[str, str]:
    """Units of every (flattened) field of a ``ros2msg`` schema, where stated.

    Parameters
    ----------
    schema_name
        ``pkg/msg/Name`` of the top-level type.
    schema_text
        The schema (top-level text, then ``MSG: pkg/Name`` sections).

    Returns
    -------
    dict
        Flattened field name (``header.stamp.sec``) -> unit (``s``).
    """
    sections = schema_text.split(DELIMITER)
    defs: dict[str, list[tuple[str, str, str]]] = {}
    pkg, _, name = schema_name.partition("/msg/")
    for k, section in enumerate(sections):
        lines = section.strip("\n").splitlines()
        if k == 0:
            type_name = f"{pkg}/{name}"
        else:
            type_name = lines[0].removeprefix("MSG: ").strip()
            lines = lines[1:]
        fields = []
        for line in lines:
            code, _, comment = line.partition("#")
            words = code.split()
            if len(words) < 2 or "=" in code:
                continue
            kind = words[0].split("[")[0]
            unit = _UNIT.search(comment)
            fields.append((words[1], kind, unit.group(1) if unit else ""))
        defs[type_name] = fields
    out: dict[str, str] = {}

    def walk(type_name: str, prefix: str, depth: int) -> None:
        package = type_name.split("/")[0]
        for field_name, kind, unit in defs.get(type_name, []):
            key = f"{prefix}{field_name}"
            unit = unit or _KNOWN_UNITS.get((type_name, field_name), "")
            if unit:
                out[key] = unit
            nested = kind if "/" in kind else f"{package}/{kind}"
            if nested in defs and depth < 16:
                walk(nested, key + ".", depth + 1)

    walk(f"{pkg}/{name}", "", 0)
    return out


def flatten(message: Any, prefix: str = "") -> dict[str, Any]:
    """Fields of a decoded message as ``{flattened name: value}``, in definition order.

    Nested messages add ``name.`` to their fields' names, array elements ``[i]``; bytes become
    a hex string.
    """
    out: dict[str, Any] = {}
    slots = getattr(message, "__slots__", None)
    if slots is None:
        out[prefix.rstrip(".")] = message
        return out
    for name in slots:
        value = getattr(message, name)
        key = f"{prefix}{name}"
        if isinstance(value, (bytes, bytearray)):
            out[key] = bytes(value).hex()
        elif isinstance(value, (list, tuple)) or type(value).__name__ == "ndarray":
            for i, item in enumerate(value):
                if hasattr(item, "__slots__"):
                    out.update(flatten(item, f"{key}[{i}]."))
                else:
                    out[f"{key}[{i}]"] = item
        elif hasattr(value, "__slots__"):
            out.update(flatten(value, key + "."))
        else:
            out[key] = value
    return out


def _base(column: str) -> str:
    """``a[3].b`` -> ``a.b``: the field a column belongs to (for its unit)."""
    return re.sub(r"\[\d+\]", "", column)


def _cell(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return (
            repr(value)
            if math.isfinite(value)
            else ("nan" if math.isnan(value) else ("inf" if value > 0 else "-inf"))
        )
    return str(value)


def _file_name(topic: str, fmt: str) -> str:
    return topic.strip("/").replace("/", "__") + f".{fmt}"


def export(
    path: str | os.PathLike[str],
    fmt: str = "csv",
    topics: Iterable[str] | None = None,
    out_dir: str | os.PathLike[str] | None = None,
) -> list[Path]:
    """Write one table per topic of a recording.

    Parameters
    ----------
    path
        A complete MCAP file.
    fmt
        ``csv`` or ``parquet`` (:data:`FORMATS`; Parquet needs ``pyarrow``).
    topics
        Only these topics (all when None); each must be in the file.
    out_dir
        Folder of the tables (created if missing); the file's folder when None.

    Returns
    -------
    list of Path
        The files written, in topic order.

    Raises
    ------
    McapFormatError
        If the file cannot be read or a topic is not in it.
    ValueError
        If ``fmt`` is not one of :data:`FORMATS`.
    """
    from mcap.reader import make_reader

    if fmt not in FORMATS:
        raise ValueError(f"--format {fmt!r}: must be one of {', '.join(FORMATS)}")
    path = Path(path)
    messages = read_messages(path)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    channels = {ch.topic: ch for ch in summary.channels.values()}
    wanted = sorted(channels) if topics is None else list(topics)
    missing = [t for t in wanted if t not in channels]
    if missing:
        raise McapFormatError(
            f"{path}: no topic {', '.join(missing)} (it has {', '.join(sorted(channels))})"
        )
    out = Path(out_dir) if out_dir is not None else path.parent
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for topic in wanted:
        schema = summary.schemas[channels[topic].schema_id]
        units = field_units(schema.name, schema.data.decode())
        rows = []
        columns: dict[str, None] = {"log_time_ns": None, "publish_time_ns": None}
        for m in messages:
            if m.topic != topic:
                continue
            row = {"log_time_ns": m.log_time_ns, "publish_time_ns": m.publish_time_ns}
            row.update(flatten(m.message))
            columns.update(dict.fromkeys(row))
            rows.append(row)
        names = list(columns)
        header = [
            f"{c} [ns]" if c in ("log_time_ns", "publish_time_ns")
            else (f"{c} [{units[_base(c)]}]" if _base(c) in units else c)
            for c in names
        ]  # fmt: skip
        target = out / _file_name(topic, fmt)
        if fmt == "csv":
            with open(target, "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(header)
                for row in rows:
                    w.writerow([_cell(row[c]) if c in row else "" for c in names])
        else:
            _write_parquet(target, header, names, rows)
        written.append(target)
    return written


def _write_parquet(target: Path, header: list[str], names: list[str], rows: list[dict]) -> None:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as exc:  # pinned in ros_ws/requirements.txt
        raise McapFormatError(f"--format parquet needs pyarrow ({exc})") from None
    table = pa.table({h: [row.get(c) for row in rows] for h, c in zip(header, names, strict=True)})
    pq.write_table(table, target)
