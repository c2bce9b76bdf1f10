"""``LogWriter``: writes ``s2r-log/1`` MCAP files that survive a crash.

Messages go into small chunks (``chunk_size`` bytes, at most 64 KiB uncompressed), and a
chunk is also closed once ``flush_every_s`` seconds of log time have passed. Every closed
chunk is handed to the operating system at once (the file is unbuffered), so a crash, a
SIGKILL or a Ctrl-C loses at most the chunk in progress: ``read_log`` recovers the rest.

While it is written, the log is ``NAME.partial`` (``NAME.2.partial``... if that is taken:
an unfinished log is never overwritten); ``close()`` finishes it and renames it to
``NAME``, replacing a file there only then. A writer that dies (SIGKILL, a crash) or whose
``with`` block ends in an exception (Ctrl-C included) leaves the partial file, finished
when it could be, for ``read_log`` to recover, and any old ``NAME`` as it was: nothing
that looks like a complete recording. A recorder that is stopped by Ctrl-C as a matter
of course catches ``KeyboardInterrupt`` inside the ``with`` block.

    with LogWriter("run.mcap", rig={"track_half_length_m": 0.3}) as log:
        log.start_episode(t_ns, "balance")
        log.measurement(t_ns, x=0.01, theta=0.02)
        log.command(t_ns, u=0.3)
        log.end_episode(t_ns + 10**9, "fall")

Times are integer nanoseconds (MCAP ``log_time``) on one epoch of the writer's choice.
"""

from __future__ import annotations

import errno
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer

from s2r_sysid import __version__
from s2r_sysid.errors import S2RError
from s2r_sysid.logio import contract as C
from s2r_sysid.outputs import PARTIAL_SUFFIX, partial_path

#: Largest chunk the contract allows (uncompressed bytes).
MAX_CHUNK_SIZE = 64 * 1024
DEFAULT_CHUNK_SIZE = 32 * 1024
_U64 = 2**64


def available_compression() -> str:
    """``zstd`` if ``zstandard`` is installed, else ``lz4`` if ``lz4`` is, else ``none``."""
    try:
        import zstandard  # noqa: F401

        return "zstd"
    except ImportError:
        pass
    try:
        import lz4.frame  # noqa: F401

        return "lz4"
    except ImportError:
        return "none"


def _compression(name: str) -> CompressionType:
    name = available_compression() if name == "auto" else name
    table = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
    if name not in table:
        raise S2RError(f"compression = {name!r}; expected auto, zstd, lz4 or none")
    try:
        if name == "zstd":
            import zstandard  # noqa: F401
        elif name == "lz4":
            import lz4.frame  # noqa: F401
    except ImportError:
        package = "zstandard" if name == "zstd" else "lz4"
        raise S2RError(f"compression = {name!r} needs the {package} package (pip install {package})") from None
    return table[name]


def metadata_value(value: Any) -> str:
    """A metadata value as the contract's string (floats in shortest round-trip form)."""
    if isinstance(value, str):
        return value
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float) or hasattr(value, "item"):
        return repr(float(value))
    if isinstance(value, (list, tuple)):
        return ",".join(metadata_value(v) for v in value)
    return str(value)


def check_rig(rig: Mapping[str, Any], *, source: str = "rig") -> dict[str, str]:
    """Rig metadata as strings; contract keys must be positive finite numbers."""
    out = {}
    for key, value in rig.items():
        k = str(key)
        if not k:
            raise S2RError(f"{source}: empty metadata key")
        s = metadata_value(value)
        if k in C.RIG_KEYS:
            try:
                v = float(s)
            except ValueError:
                raise S2RError(f"{source}: {k} = {s!r} is not a number") from None
            if not math.isfinite(v) or v <= 0:
                raise S2RError(f"{source}: {k} = {s!r} must be a positive finite number")
        out[k] = s
    return out


class _UnbufferedFile:
    """What ``mcap.writer.Writer`` writes to: every write reaches the OS at once. Opened
    at the first free one of ``NAME.partial``, ``NAME.2.partial``, ... (``path``)."""

    def __init__(self, final: Path, *, fsync: bool):
        for k in range(1, 100):
            p = partial_path(final) if k == 1 else final.with_name(f"{final.name}.{k}{PARTIAL_SUFFIX}")
            try:
                self._f = open(p, "xb", buffering=0)
            except FileExistsError:
                continue
            break
        else:
            raise FileExistsError(errno.EEXIST, f"{partial_path(final)} and 98 more unfinished logs exist")
        self.path = p
        self._fsync = fsync

    def write(self, data) -> int:
        view = memoryview(data)
        while view.nbytes:
            n = self._f.write(view)
            view = view[n:]
        return len(data)

    def tell(self) -> int:
        return self._f.tell()

    def flush(self) -> None:
        if self._fsync:
            os.fsync(self._f.fileno())

    def close(self) -> None:
        self._f.close()

    def sync(self) -> None:
        os.fsync(self._f.fileno())


def _check_time(t_ns, what: str) -> int:
    if isinstance(t_ns, bool) or not isinstance(t_ns, (int,)) and not hasattr(t_ns, "__index__"):
        raise S2RError(f"{what} = {t_ns!r}: log times are integer nanoseconds")
    t = int(t_ns)
    if not (0 <= t < _U64):
        raise S2RError(f"{what} = {t} ns is outside [0, 2^64)")
    return t


def _number(value, topic: str, name: str) -> float:
    if isinstance(value, bool):
        raise S2RError(f"{topic}: field {name} = {value!r} is not a number")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise S2RError(f"{topic}: field {name} = {value!r} is not a number") from None
    return v


class LogWriter:
    """Writes one ``s2r-log/1`` file. Use as a context manager (``close`` finishes it).

    ``rig``: the ``rig`` metadata (contract keys ``contract.RIG_KEYS`` and any others;
    values become strings). ``compression``: ``auto`` (zstd, else lz4, else none),
    ``zstd``, ``lz4`` or ``none``. ``chunk_size``: bytes per chunk (<= 64 KiB).
    ``flush_every_s``: also close a chunk after this much log time (s). ``fsync``: also
    fsync each chunk (survives power loss, slower). ``metadata``: extra metadata records
    ``{name: {key: value}}``.
    """

    def __init__(self, path: str | os.PathLike, *, rig: Mapping[str, Any] | None = None,
                 compression: str = "auto", chunk_size: int = DEFAULT_CHUNK_SIZE,
                 flush_every_s: float = 1.0, fsync: bool = False,
                 metadata: Mapping[str, Mapping[str, Any]] | None = None):
        if not (256 <= int(chunk_size) <= MAX_CHUNK_SIZE):
            raise S2RError(f"chunk_size = {chunk_size!r} bytes is outside [256, {MAX_CHUNK_SIZE}]")
        if not (float(flush_every_s) > 0):
            raise S2RError(f"flush_every_s = {flush_every_s!r} s must be > 0")
        rig_meta = check_rig(rig or {})
        comp = _compression(compression)
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = _UnbufferedFile(self.path, fsync=fsync)
        except OSError as exc:
            raise S2RError(f"{self.path}: cannot write log: {exc.strerror}") from None
        #: where the log is while it is written (renamed to ``path`` by ``close``)
        self.partial_path = self._file.path
        # The Writer closes a chunk once it exceeds chunk_size; leave room for one record.
        self._mcap = Writer(self._file, chunk_size=max(128, int(chunk_size) - 4096),
                            compression=comp,
                            index_types=IndexType.CHUNK | IndexType.METADATA | IndexType.ATTACHMENT)
        self._mcap.start(profile=C.VERSION, library=f"s2r-sysid/{__version__}; {LIBRARY_IDENTIFIER}")
        self._mcap.add_metadata(C.RIG_METADATA, rig_meta)
        for name, data in (metadata or {}).items():
            self._mcap.add_metadata(str(name), {str(k): metadata_value(v) for k, v in data.items()})
        self._channels: dict[str, int] = {}
        for topic in (C.TOPIC_COMMAND, C.TOPIC_MEASUREMENT, C.TOPIC_EPISODE):
            self._channel(topic)
        self._flush_ns = int(float(flush_every_s) * 1e9)
        self._last_flush: int | None = None
        self.counts: dict[str, int] = {t: 0 for t in C.TOPICS}
        self._closed = False
        self.rig = rig_meta

    # -- plumbing ------------------------------------------------------------------
    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            name, _ = C.SCHEMAS[topic]
            sid = self._mcap.register_schema(name=name, encoding=C.SCHEMA_ENCODING,
                                             data=C.schema_bytes(topic))
            cid = self._mcap.register_channel(topic=topic, message_encoding=C.MESSAGE_ENCODING,
                                              schema_id=sid)
            self._channels[topic] = cid
        return cid

    def _add(self, topic: str, t_ns: int, doc: dict, publish_ns: int | None = None) -> None:
        if self._closed:
            raise S2RError(f"{self.path}: log already closed")
        t = _check_time(t_ns, f"{topic} log_time")
        pub = t if publish_ns is None else _check_time(publish_ns, f"{topic} publish_time")
        if self._last_flush is None:
            self._last_flush = t
        elif t - self._last_flush >= self._flush_ns:
            self._mcap.flush()
            self._last_flush = t
        data = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()
        self._mcap.add_message(self._channel(topic), log_time=t, data=data, publish_time=pub,
                               sequence=self.counts[topic] & 0xFFFFFFFF)
        self.counts[topic] += 1

    # -- the contract topics ---------------------------------------------------------
    def command(self, t_ns: int, u: float, **fields: Any) -> None:
        """``/cartpole/command`` at ``t_ns`` (when sent): ``u`` in [-1, 1]."""
        v = _number(u, C.TOPIC_COMMAND, "u")
        if not math.isfinite(v):
            raise S2RError(f"{C.TOPIC_COMMAND}: field u = {u!r} is not finite")
        doc = {"u": v}
        doc.update(_extra(C.TOPIC_COMMAND, fields))
        self._add(C.TOPIC_COMMAND, t_ns, doc)

    def measurement(self, t_ns: int, x: float, theta: float, *, publish_time_ns: int | None = None,
                    **fields: Any) -> None:
        """``/cartpole/measurement`` received at ``t_ns``: ``x`` m, ``theta`` rad, optional
        ``x_dot``, ``theta_dot`` and raw sensor fields (non-finite optional values are
        left out: not available)."""
        xv = _number(x, C.TOPIC_MEASUREMENT, "x")
        tv = _number(theta, C.TOPIC_MEASUREMENT, "theta")
        for name, v in (("x", xv), ("theta", tv)):
            if not math.isfinite(v):
                raise S2RError(f"{C.TOPIC_MEASUREMENT}: field {name} = {v!r} is not finite")
        doc = {"x": xv, "theta": tv}
        doc.update(_extra(C.TOPIC_MEASUREMENT, fields))
        self._add(C.TOPIC_MEASUREMENT, t_ns, doc, publish_time_ns)

    def episode(self, t_ns: int, event: str, reason: str = "") -> None:
        """``/cartpole/episode`` ``start`` or ``end`` with a ``reason``."""
        if event not in C.EPISODE_EVENTS:
            raise S2RError(f"{C.TOPIC_EPISODE}: event = {event!r}; expected start or end")
        self._add(C.TOPIC_EPISODE, t_ns, {"event": event, "reason": str(reason)})

    def start_episode(self, t_ns: int, reason: str = "") -> None:
        self.episode(t_ns, "start", reason)

    def end_episode(self, t_ns: int, reason: str = "") -> None:
        self.episode(t_ns, "end", reason)

    def raw(self, t_ns: int, line: str) -> None:
        """``/cartpole/raw``: a raw serial line."""
        self._add(C.TOPIC_RAW, t_ns, {"line": str(line)})

    def metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """An extra metadata record (string values)."""
        self._mcap.add_metadata(str(name), {str(k): metadata_value(v) for k, v in data.items()})

    def flush(self) -> None:
        """Close the chunk in progress and hand it to the OS."""
        if not self._closed:
            self._mcap.flush()

    # -- lifetime --------------------------------------------------------------------
    def close(self) -> Path:
        """Finish the file (summary, footer) and rename it from ``partial_path`` to
        ``path``; idempotent."""
        if not self._closed:
            self._finish(sync=True)
            os.replace(self.partial_path, self.path)
        return self.path

    def abort(self) -> Path:
        """Finish the file but leave it at ``partial_path`` (``path`` is not touched)."""
        if not self._closed:
            self._finish()
        return self.partial_path

    def _finish(self, *, sync: bool = False) -> None:
        self._closed = True
        try:
            self._mcap.finish()
            if sync:
                self._file.sync()
        finally:
            self._file.close()

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
            return
        if self._closed:
            return
        try:
            kept = self.abort()
        except Exception:  # the file stays as far as it got: read_log recovers it
            kept = self.partial_path
        if isinstance(exc, BaseException) and hasattr(exc, "add_note"):
            exc.add_note(f"the unfinished log is kept as {kept}")


def _extra(topic: str, fields: Mapping[str, Any]) -> dict:
    out = {}
    for k, v in fields.items():
        if v is None:
            continue
        if isinstance(v, str):
            out[k] = v
            continue
        f = _number(v, topic, k)
        if math.isfinite(f):
            out[k] = f
    return out
