"""The log contract ``s2r-log/1``: topics, message schemas and rig metadata keys.

This module is the single source of the contract (docs/log-format.md describes it for
outside implementers; ``s2r_sysid/logio/schemas/*.json`` ship the same schemas as files,
and a test holds them equal).

* An MCAP file; message encoding ``json``, schema encoding ``jsonschema``.
* ``/cartpole/command``      ``{"u": number}``: normalised command in [-1, 1] sent to the
  motor driver; log_time (ns) is when it was sent.
* ``/cartpole/measurement``  ``{"x": number, "theta": number}`` (m, rad) with optional
  ``x_dot`` (m/s), ``theta_dot`` (rad/s) and raw sensor fields; log_time is when the host
  received the frame, publish_time the rig's own sample time if it has one.
* ``/cartpole/episode``      ``{"event": "start" | "end", "reason": string}``.
* ``/cartpole/raw``          ``{"line": string}`` (optional): the raw serial line.
* Metadata record ``rig`` with string values; optional keys ``RIG_KEYS``; other keys are
  allowed (what the user measured by hand).

Conventions: x = 0 at track centre, positive where u > 0 pushes the cart; theta = 0
upright, positive when the pole's tip leans toward +x, +-pi hanging. SI units. Unknown
topics and fields are ignored by readers.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import MappingProxyType

#: Version tag of this contract; written as the MCAP header profile.
VERSION = "s2r-log/1"

MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"

TOPIC_COMMAND = "/cartpole/command"
TOPIC_MEASUREMENT = "/cartpole/measurement"
TOPIC_EPISODE = "/cartpole/episode"
TOPIC_RAW = "/cartpole/raw"

#: Contract topics, in the order documented.
TOPICS: tuple[str, ...] = (TOPIC_COMMAND, TOPIC_MEASUREMENT, TOPIC_EPISODE, TOPIC_RAW)

#: Name of the metadata record holding the rig description.
RIG_METADATA = "rig"
#: Values of the ``rig`` record's ``rig`` key that name the program that wrote the log
#: (``deploy`` and ``record``), not the rig: logs of one rig by both still agree on the rig.
PROGRAM_RIG_LABELS: tuple[str, ...] = ("s2r-sysid deploy", "s2r-sysid record")

#: Optional contract keys of the ``rig`` metadata record (string values, SI units). A
#: reader takes a key present here as a measured, known value.
RIG_KEYS: tuple[str, ...] = (
    "mass_cart_kg",
    "mass_pole_kg",
    "pole_length_m",
    "track_half_length_m",
    "force_max_n",
    "control_period_s",
)

#: Optional measurement fields with a defined meaning (SI units). Raw sensor fields the
#: project's rigs write; any other numeric field is allowed too.
MEASUREMENT_OPTIONAL = ("x_dot", "theta_dot")
RAW_SENSOR_FIELDS = {
    "range_neg": "m, ultrasonic distance from the cart's -x face to the -x end stop",
    "range_pos": "m, ultrasonic distance from the cart's +x face to the +x end stop",
    "gyro": "rad/s, pole rate gyro reading (bias included)",
}

EPISODE_EVENTS = ("start", "end")

#: Frames further apart than this many median frame periods split episodes when a log
#: has no ``/cartpole/episode`` messages.
GAP_PERIODS = 5.0

_DRAFT = "https://json-schema.org/draft/2020-12/schema"

COMMAND_SCHEMA = {
    "$schema": _DRAFT,
    "$id": "s2r-log/1/cartpole.command",
    "title": "cartpole.command",
    "description": "Normalised motor command actually sent to the motor driver "
                   "(log_time: when it was sent).",
    "type": "object",
    "properties": {
        "u": {"type": "number", "minimum": -1, "maximum": 1,
              "description": "normalised command; u > 0 pushes the cart toward +x"},
    },
    "required": ["u"],
}

MEASUREMENT_SCHEMA = {
    "$schema": _DRAFT,
    "$id": "s2r-log/1/cartpole.measurement",
    "title": "cartpole.measurement",
    "description": "One measurement frame (log_time: when the host received it; "
                   "publish_time: the rig's own sample time, if it has one). "
                   "Other numeric fields are raw sensor values.",
    "type": "object",
    "properties": {
        "x": {"type": "number", "description": "cart position, m, 0 at track centre"},
        "theta": {"type": "number",
                  "description": "pole angle, rad, 0 upright, + tip toward +x, +-pi hanging"},
        "x_dot": {"type": "number", "description": "cart velocity, m/s (if the rig estimates it)"},
        "theta_dot": {"type": "number",
                      "description": "pole angular velocity, rad/s (if the rig estimates it)"},
        "range_neg": {"type": "number", "description": RAW_SENSOR_FIELDS["range_neg"]},
        "range_pos": {"type": "number", "description": RAW_SENSOR_FIELDS["range_pos"]},
        "gyro": {"type": "number", "description": RAW_SENSOR_FIELDS["gyro"]},
    },
    "required": ["x", "theta"],
}

EPISODE_SCHEMA = {
    "$schema": _DRAFT,
    "$id": "s2r-log/1/cartpole.episode",
    "title": "cartpole.episode",
    "description": "Episode boundary: start, or end (reset, fall, track limit, ...).",
    "type": "object",
    "properties": {
        "event": {"type": "string", "enum": list(EPISODE_EVENTS)},
        "reason": {"type": "string",
                   "description": "why: e.g. swing, balance, fall, track_limit, time_limit"},
    },
    "required": ["event", "reason"],
}

RAW_SCHEMA = {
    "$schema": _DRAFT,
    "$id": "s2r-log/1/cartpole.raw",
    "title": "cartpole.raw",
    "description": "A raw line as received from the rig's serial port.",
    "type": "object",
    "properties": {"line": {"type": "string"}},
    "required": ["line"],
}

#: ``topic -> (schema name, JSON schema)``.
SCHEMAS = MappingProxyType({
    TOPIC_COMMAND: ("cartpole.command", COMMAND_SCHEMA),
    TOPIC_MEASUREMENT: ("cartpole.measurement", MEASUREMENT_SCHEMA),
    TOPIC_EPISODE: ("cartpole.episode", EPISODE_SCHEMA),
    TOPIC_RAW: ("cartpole.raw", RAW_SCHEMA),
})


def schema_dir() -> Path:
    """Folder of the shipped ``*.json`` schema files."""
    return Path(__file__).resolve().parent / "schemas"


def schema_file(topic: str) -> Path:
    """Path of the shipped schema file of ``topic`` (e.g. ``cartpole.command.json``)."""
    return schema_dir() / f"{SCHEMAS[topic][0]}.json"


def schema_bytes(topic: str) -> bytes:
    """The schema of ``topic`` as written into MCAP files (compact JSON, UTF-8)."""
    return json.dumps(SCHEMAS[topic][1], separators=(",", ":"), sort_keys=True).encode()


def write_schema_files(folder: str | Path | None = None) -> list[Path]:
    """(Re)write the shipped schema files from the dicts above."""
    from s2r_sysid.outputs import write_text

    out_dir = Path(folder) if folder is not None else schema_dir()
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for topic in TOPICS:
        name, schema = SCHEMAS[topic]
        p = out_dir / f"{name}.json"
        write_text(p, json.dumps(schema, indent=2) + "\n")
        paths.append(p)
    return paths
