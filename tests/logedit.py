"""Test helper (not a test module): copies of a contract log with corrupted content, as a
foreign writer or a wrong unit setting would produce them (``LogWriter`` itself refuses
non-finite values)."""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import Writer

from s2r_sysid.logio import contract as C


def rewrite_log(src: Path, dst: Path, *, scale: Mapping[str, float] | None = None, time_scale: float = 1.0,
                replace: Mapping[tuple[str, int], float] | None = None,
                theta: Callable[[float], float] | None = None) -> Path:
    """``src`` copied to ``dst`` (same metadata, topics, episode events) with fields
    multiplied (``scale``: ``{"x": 1000.0, "theta": -1.0, "u": 255.0}``), log times
    stretched about the first message (``time_scale``) and single values replaced
    (``replace``: ``{(field, k): value}``, the ``k``-th message carrying ``field``, e.g.
    ``{("theta", 300): nan}``; written as JSON ``NaN``/``Infinity``) and each measurement's
    theta replaced by ``theta(theta_c)`` (``theta_c``: the logged, wrapped theta made
    continuous over the whole file, as a rig with a counting encoder logs it)."""
    scale = dict(scale or {})
    replace = dict(replace or {})
    with open(src, "rb") as f:
        reader = make_reader(f)
        metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        messages = [(ch.topic, msg.log_time, msg.data) for _, ch, msg in reader.iter_messages(log_time_order=True)]
    t0 = min(t for _, t, _ in messages)
    seen: dict[str, int] = {}
    prev = cont = None
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start(profile=C.VERSION)
        for name, data in metadata:
            w.add_metadata(name, data)
        channels: dict[str, int] = {}
        for topic, t, data in messages:
            if topic not in channels:
                channels[topic] = w.register_channel(topic, C.MESSAGE_ENCODING, 0)
            doc = json.loads(data)
            if topic in (C.TOPIC_COMMAND, C.TOPIC_MEASUREMENT):
                for name in list(doc):
                    if name in scale:
                        doc[name] *= scale[name]
                    k = seen.get(name, 0)
                    seen[name] = k + 1
                    if (name, k) in replace:
                        doc[name] = replace[(name, k)]
            if theta is not None and topic == C.TOPIC_MEASUREMENT:
                th = float(doc["theta"])
                cont = th if prev is None else cont + math.remainder(th - prev, 2 * math.pi)
                prev = th
                doc["theta"] = float(theta(cont))
            lt = t0 + int(round((t - t0) * time_scale))
            w.add_message(channels[topic], log_time=lt, publish_time=lt, data=json.dumps(doc).encode())
        w.finish()
    return dst
