"""The MCAP and JSON codec shared by the scenario files (:mod:`sah_cli.scenario.io`) and the
simulation logs (:mod:`sah_cli.sim.simlog`).

Both are MCAP files with ``json`` channels and a metadata record. This module holds what they
have in common: strict-JSON values (non-finite floats as ``"NaN"`` / ``"Infinity"`` /
``"-Infinity"``, typed decoders that raise on foreign values, bit-exact base64 arrays, polylines
and polygons), the atomic write (hidden temporary file in the same folder, then ``os.replace``)
and the checked read of a metadata record and chosen topics. Every failure that concerns a file
is a one-line :class:`~sah_cli.types.SahError` naming it.
"""

from __future__ import annotations

import base64
import errno
import json
import math
import os
import struct
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, NoReturn

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from shapely.errors import ShapelyError
from shapely.geometry import MultiPolygon, Polygon
from zstandard import ZstdError

from sah_cli.types import SahError

__all__ = [
    "DECODE_ERRORS", "NON_FINITE", "RawMcap", "atomic_write", "brief", "dec_array", "dec_bool", "dec_float",
    "dec_int", "dec_ints", "dec_opt_int", "dec_polygon", "dec_polyline", "dec_str", "dumps", "enc_array",
    "enc_float", "enc_polygon", "enc_polyline", "fail", "read_mcap",
]

_MAGIC = b"\x89MCAP0\r\n"
_ARRAY_DTYPES = frozenset({"<f8", "<i8", "|u1", "|b1"})
#: How non-finite floats are spelled in strict JSON.
NON_FINITE = ("NaN", "Infinity", "-Infinity")

# Errors the mcap reader can raise on damaged input (struct.error is not an McapError).
_MCAP_ERRORS = (McapError, struct.error, EOFError, ValueError, KeyError, IndexError, OverflowError,
                ZstdError, MemoryError)
#: Errors that decoding a damaged or foreign JSON payload can raise.
DECODE_ERRORS = (KeyError, TypeError, ValueError, IndexError, AttributeError, OverflowError,
                 RecursionError, ShapelyError)


# ---------------------------------------------------------------------------------------------- errors
def fail(path: Path, problem: str) -> NoReturn:
    """Raise the one-line ``SahError("<path>: <problem>")``."""
    raise SahError(f"{path}: {problem}")


def brief(exc: BaseException, limit: int = 160) -> str:
    """``Type: message`` of an exception on one line, shortened to ``limit`` characters."""
    text = " ".join(f"{type(exc).__name__}: {exc}".split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ---------------------------------------------------------------------------------------------- values
def enc_float(x: float) -> float | str:
    """A float as a strict-JSON value (non-finite values become "NaN", "Infinity", "-Infinity")."""
    x = float(x)
    if math.isfinite(x):
        return x
    return "NaN" if math.isnan(x) else ("Infinity" if x > 0 else "-Infinity")


def dec_float(v: Any) -> float:
    """The inverse of :func:`enc_float`; raises on anything but a number or a non-finite spelling."""
    if isinstance(v, bool) or not isinstance(v, (int, float, str)):
        raise TypeError(f"expected a number, got {type(v).__name__}")
    if isinstance(v, str) and v not in NON_FINITE:
        raise ValueError(f"expected a number, got {v!r}")
    return float(v)


def dec_int(v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise TypeError(f"expected an integer, got {type(v).__name__}")
    return v


def dec_opt_int(v: Any) -> int | None:
    return None if v is None else dec_int(v)


def dec_bool(v: Any) -> bool:
    if not isinstance(v, bool):
        raise TypeError(f"expected a boolean, got {type(v).__name__}")
    return v


def dec_str(v: Any) -> str:
    if not isinstance(v, str):
        raise TypeError(f"expected a string, got {type(v).__name__}")
    return v


def dec_ints(v: Any) -> tuple[int, ...]:
    if not isinstance(v, list):
        raise TypeError(f"expected a list, got {type(v).__name__}")
    return tuple(dec_int(x) for x in v)


def enc_array(arr: np.ndarray) -> dict:
    """An array as ``{"dtype", "shape", "data"}`` (base64 of the little-endian bytes: bit-exact)."""
    arr = np.asarray(arr)
    dtype = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
    if dtype.str not in _ARRAY_DTYPES:
        raise ValueError(f"cannot store arrays of dtype {arr.dtype}")
    raw = np.ascontiguousarray(arr, dtype=dtype).tobytes()
    return {"dtype": dtype.str, "shape": list(arr.shape), "data": base64.b64encode(raw).decode("ascii")}


def dec_array(d: Any) -> np.ndarray:
    dtype = dec_str(d["dtype"])
    if dtype not in _ARRAY_DTYPES:
        raise ValueError(f"unsupported array dtype {dtype!r}")
    shape = dec_ints(d["shape"])
    raw = base64.b64decode(dec_str(d["data"]), validate=True)
    return np.frombuffer(raw, dtype=np.dtype(dtype)).reshape(shape).copy()


def enc_polyline(xy: np.ndarray) -> list[list[float]]:
    return np.asarray(xy, dtype=np.float64).tolist()


def dec_polyline(v: Any) -> np.ndarray:
    if not isinstance(v, list):
        raise TypeError(f"expected a list of points, got {type(v).__name__}")
    return np.array([[dec_float(c) for c in p] for p in v], dtype=np.float64)


def enc_polygon(poly: Polygon | MultiPolygon) -> dict:
    """A polygon as its exterior and interior rings (a MultiPolygon as ``{"polygons": [...]}``)."""
    if isinstance(poly, MultiPolygon):
        return {"polygons": [enc_polygon(p) for p in poly.geoms]}
    if not isinstance(poly, Polygon):
        raise TypeError(f"expected a Polygon, got {type(poly).__name__}")
    if poly.is_empty:
        return {"exterior": [], "interiors": []}
    return {"exterior": [list(c) for c in poly.exterior.coords],
            "interiors": [[list(c) for c in ring.coords] for ring in poly.interiors]}


def dec_polygon(d: Any) -> Polygon | MultiPolygon:
    if "polygons" in d:
        parts = d["polygons"]
        if not isinstance(parts, list):
            raise TypeError("polygons must be a list")
        return MultiPolygon([dec_polygon(p) for p in parts])
    exterior = dec_polyline(d["exterior"])
    if len(exterior) == 0:
        return Polygon()
    if not isinstance(d["interiors"], list):
        raise TypeError("interiors must be a list")
    return Polygon(exterior, [dec_polyline(r) for r in d["interiors"]])


def dumps(obj: Any) -> bytes:
    """Compact strict JSON (no NaN) as UTF-8 bytes."""
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode("utf-8")


# ---------------------------------------------------------------------------------------------- writing
def atomic_write(path: Path, fill: Callable[[BinaryIO], None]) -> None:
    """Write ``path`` through ``fill(f)`` atomically.

    ``fill`` writes into a hidden ``.<name>.<pid>.<hex>.tmp`` in the same folder, which is then
    fsynced and moved over ``path`` with ``os.replace``; any exception removes it. Missing parent
    folders are created.

    Raises:
        SahError: the file cannot be written (permissions, full disk, ...).
    """
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except OSError as e:
        fail(path, f"cannot write ({e.strerror or e})")
    try:
        with os.fdopen(fd, "wb") as f:
            fill(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        if isinstance(e, OSError):
            raise SahError(f"{path}: cannot write ({e.strerror or e})") from e
        raise


# ---------------------------------------------------------------------------------------------- reading
@dataclass
class RawMcap:
    """The sah metadata record and the messages ``(log time ns, bytes)`` of chosen topics of one MCAP."""

    metadata: dict[str, str] | None
    messages: dict[str, list[tuple[int, bytes]]]
    encodings: dict[str, str]


def _check_magic(f: BinaryIO, path: Path) -> int:
    """Check the leading and trailing MCAP magic; returns the file size."""
    head = f.read(len(_MAGIC))
    if not head:
        fail(path, "empty file, not an MCAP file")
    if head != _MAGIC[: len(head)]:
        fail(path, "not an MCAP file (bad magic)")
    size = f.seek(0, os.SEEK_END)
    if size < 2 * len(_MAGIC):
        fail(path, f"truncated MCAP file ({size} bytes)")
    f.seek(size - len(_MAGIC))
    if f.read(len(_MAGIC)) != _MAGIC:
        fail(path, "truncated or unfinished MCAP file (no footer; the writer was interrupted or the "
                   "file was cut)")
    f.seek(0)
    return size


def read_mcap(path: Path, topics: tuple[str, ...], *, metadata_name: str, kind: str) -> RawMcap:
    """Read the ``metadata_name`` metadata record and the messages of ``topics`` (only when the
    record exists), turning every failure into a one-line SahError naming the file (``kind`` names
    what the file should be: "scenario file", "simulation log")."""
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        fail(path, "no such file")
    except IsADirectoryError:
        fail(path, f"is a folder, not a {kind}")
    except OSError as e:
        fail(path, f"cannot read ({e.strerror or e})")
    with f:
        try:
            size = _check_magic(f, path)
            # no record can be longer than the file: a damaged length field fails fast instead of
            # asking for gigabytes
            reader = SeekingReader(f, validate_crcs=True, record_size_limit=size)
            metadata = None
            for record in reader.iter_metadata():
                if record.name == metadata_name:
                    metadata = dict(record.metadata)
                    break
            messages: dict[str, list[tuple[int, bytes]]] = {t: [] for t in topics}
            encodings: dict[str, str] = {}
            if topics and metadata is not None:
                for _schema, channel, message in reader.iter_messages(topics=list(topics),
                                                                      log_time_order=False):
                    messages[channel.topic].append((int(message.log_time), bytes(message.data)))
                    encodings[channel.topic] = channel.message_encoding
        except OSError as e:
            if e.errno == errno.EINVAL:  # a seek to a damaged (negative) offset
                fail(path, f"corrupt MCAP file (bad offset: {e.strerror or e})")
            fail(path, f"cannot read ({e.strerror or e})")
        except _MCAP_ERRORS as e:
            fail(path, f"corrupt MCAP file ({brief(e)})")
    return RawMcap(metadata, messages, encodings)
