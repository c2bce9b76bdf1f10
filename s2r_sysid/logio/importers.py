"""``s2r-sysid log import``: CSV recordings to ``s2r-log/1`` logs, one MCAP per CSV.

``--map time=COL,x=COL,theta=COL,u=COL`` names the columns (optional ``x_dot=COL``,
``theta_dot=COL``; any other ``NAME=COL`` becomes a raw measurement field). Each value
becomes ``sign * scale * raw + offset`` (``--sign theta=-1``, ``--scale x=0.001``,
``--offset theta=3.14159``), in SI units and the project's conventions. Each row is one
frame: the measurement and the command ``u`` (the command computed for that frame) are
both logged at the row's time. Lines starting with ``#`` are comments.

Before anything is written, the converted columns go through the data checks of every
command that reads logs (``logio.checks``): values that look like millimetres, degrees,
an unnormalised ``u`` or time in ms refuse the import, with the ``--scale`` that fixes
them (``--no-unit-check`` imports them anyway; milder findings are warnings).

The importer also checks the mapping against physics and reports when the data contradict it
(``logio.checks.check_signs``):

* cart: the differenced acceleration regressed on ``u`` (and velocity) must have a
  positive ``u`` coefficient: the cart accelerates the way ``u`` pushes;
* pole: the angular acceleration regressed on ``sin(theta)``, ``x_ddot cos(theta)`` and
  ``theta_dot``: for theta = 0 upright and positive toward +x the rigid-body equation
  ``theta_ddot = (3 / 2L) (g sin(theta) - x_ddot cos(theta))`` needs a negative
  ``x_ddot cos(theta)`` coefficient (else theta's sign is flipped) and a positive
  ``sin(theta)`` one (else theta = 0 is hanging, not upright).

``--preset ini`` maps the real INI Zurich recordings (``../shared/data/ini-cartpole``):
time, position, angle, Q, with ``angle`` (and ``angleD``) sign-flipped, as established
by that check on the data, and the rig metadata known for that rig.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType

import numpy as np

from s2r_sysid.errors import S2RError
from s2r_sysid.logio.checks import CONTRADICTS, SignCheck, check_signs, check_values, enforce
from s2r_sysid.logio.writer import LogWriter, check_rig
from s2r_sysid.outputs import check_input_file, check_output_dir, check_output_file, no_leftovers
from s2r_sysid.params import parse_assignments as parse_numbers
from s2r_sysid.params import parse_pairs

REQUIRED = ("time", "x", "theta", "u")
OPTIONAL = ("x_dot", "theta_dot")



@dataclass(frozen=True)
class ImportPreset:
    """Column mapping, signs, scales, offsets and rig metadata for a known CSV source."""

    name: str
    description: str
    mapping: Mapping[str, str]
    signs: Mapping[str, float] = field(default_factory=dict)
    scales: Mapping[str, float] = field(default_factory=dict)
    offsets: Mapping[str, float] = field(default_factory=dict)
    rig: Mapping[str, str] = field(default_factory=dict)


INI = ImportPreset(
    name="ini",
    description="INI Zurich physical cart-pole recordings (SensorsINI/CartPoleSimulation, MIT)",
    mapping=MappingProxyType({
        "time": "time", "x": "position", "theta": "angle", "u": "Q",
        "x_dot": "positionD", "theta_dot": "angleD", "target_position": "target_position",
    }),
    # positive `angle` leans the pole toward -x when Q > 0 pushes toward +x (sign check)
    signs=MappingProxyType({"theta": -1.0, "theta_dot": -1.0}),
    rig=MappingProxyType({
        "track_half_length_m": "0.22",
        "control_period_s": "0.02",
        "rig": "INI Zurich physical cart-pole (Sensors Group, Institute of Neuroinformatics, UZH-ETH Zurich)",
        "source": "SensorsINI/CartPoleSimulation commit 29631817d188, "
                  "SI_Toolkit_ApplicationSpecificFiles/Experiments/PhysicalData-1/Recordings V1",
        "license": "MIT (Copyright (c) 2020 Sensors Group, Inst. of Neuroinformatics, UZH-ETH Zurich)",
        "sensing": "pole angle by potentiometer; cart position from the belt drive",
        "usable_track_length_m": "0.44",
        # the authors' hand-tuned simulator values: not measurements, so not contract keys
        "ini_hand_tuned_mass_cart_kg": "0.23",
        "ini_hand_tuned_mass_pole_kg": "0.087",
        "ini_hand_tuned_pole_length_m": "0.395",
        "ini_hand_tuned_force_max_n": "6.21",
        "ini_hand_tuned_cart_viscous_n_s_per_m": "6.34",
        "ini_hand_tuned_pole_friction": "0.00025",
        "ini_hand_tuned_note": "values of the authors' simulator config (CartPole_config_savefile.yml), "
                               "hand-tuned, not measured; pole_length is the full length (their L = 0.395/2)",
    }),
)

PRESETS: Mapping[str, ImportPreset] = MappingProxyType({INI.name: INI})


def get_import_preset(name: str) -> ImportPreset:
    try:
        return PRESETS[name]
    except KeyError:
        raise S2RError(f"--preset {name!r}: unknown import preset; known: {', '.join(PRESETS)}") from None


@dataclass(frozen=True)
class ImportConfig:
    """Options of ``s2r-sysid log import`` (see the module docstring)."""

    csvs: tuple[Path, ...]
    out: Path
    mapping: Mapping[str, str] = field(default_factory=dict)
    signs: Mapping[str, float] = field(default_factory=dict)
    scales: Mapping[str, float] = field(default_factory=dict)
    offsets: Mapping[str, float] = field(default_factory=dict)
    rig: Mapping[str, str] = field(default_factory=dict)
    preset: str | None = None
    check_signs: bool = True
    delimiter: str = ","
    #: ``False`` (``--no-unit-check``): import values that fail a unit check (``logio.checks``)
    check_units: bool = True
    #: replace existing logs in ``out`` (``--force``); without it, one is refused
    force: bool = False

    def __post_init__(self):
        object.__setattr__(self, "csvs", tuple(Path(p) for p in self.csvs))
        object.__setattr__(self, "out", Path(self.out))
        for name in ("mapping", "signs", "scales", "offsets", "rig"):
            object.__setattr__(self, name, dict(getattr(self, name)))
        if len(self.delimiter) != 1:
            raise S2RError(f"--delimiter {self.delimiter!r}: must be one character")

    def resolved(self) -> ImportConfig:
        """This config with the preset's mapping, signs, scales, offsets and rig merged
        under the explicit options (explicit ones win)."""
        if self.preset is None:
            return self
        p = get_import_preset(self.preset)
        merge = {}
        for name in ("mapping", "signs", "scales", "offsets", "rig"):
            d = dict(getattr(p, name))
            d.update(getattr(self, name))
            merge[name] = d
        return ImportConfig(csvs=self.csvs, out=self.out, preset=self.preset,
                            check_signs=self.check_signs, delimiter=self.delimiter,
                            check_units=self.check_units, force=self.force, **merge)

    def validate(self) -> None:
        """One-line errors for an incomplete or inconsistent mapping."""
        missing = [k for k in REQUIRED if k not in self.mapping]
        if missing:
            raise S2RError(f"--map needs {', '.join(f'{k}=COLUMN' for k in missing)} "
                           f"(or --preset {', '.join(PRESETS)})")
        for k, col in self.mapping.items():
            if not k.isidentifier():
                raise S2RError(f"--map {k}={col}: field name {k!r} must be an identifier")
            if not col:
                raise S2RError(f"--map {k}=: empty column name")
        for what, d in (("--sign", self.signs), ("--scale", self.scales), ("--offset", self.offsets)):
            for k, v in d.items():
                if k not in self.mapping:
                    raise S2RError(f"{what} {k}={v:g}: {k!r} is not mapped; mapped: {', '.join(self.mapping)}")
                if not math.isfinite(v):
                    raise S2RError(f"{what} {k}={v!r}: must be a finite number")
        for k, v in self.signs.items():
            if v not in (-1.0, 1.0):
                raise S2RError(f"--sign {k}={v:g}: must be 1 or -1")
            if k == "time":
                raise S2RError("--sign time=-1: time cannot be reversed")
        for k, v in self.scales.items():
            if v == 0 or (k == "time" and v < 0):
                raise S2RError(f"--scale {k}={v:g}: must be {'> 0' if k == 'time' else 'non-zero'}")
        check_rig(self.rig, source="--rig")


@dataclass(frozen=True)
class ImportResult:
    """One converted CSV."""

    source: Path
    out: Path
    rows: int
    duration_s: float
    checks: tuple[SignCheck, ...]
    warnings: tuple[str, ...]

    @property
    def contradicted(self) -> tuple[SignCheck, ...]:
        return tuple(c for c in self.checks if c.verdict == CONTRADICTS)


# --- CSV ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Table:
    """Mapped, converted columns of one CSV (SI units, project conventions)."""

    path: Path
    columns: Mapping[str, np.ndarray]
    lines: np.ndarray  # file line number of each row


#: The latest time a log can hold, s: its times are int64 nanoseconds.
MAX_TIME_S = 9.2e9


def read_csv(path: Path, config: ImportConfig) -> Table:
    """Read the mapped columns of ``path``; one-line errors name file, column, row, value."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise S2RError(f"{path}: CSV file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise S2RError(f"{path}: cannot read as UTF-8 text: {exc}") from None
    numbered = [(i + 1, line) for i, line in enumerate(text.splitlines())
                if line.strip() and not line.lstrip().startswith("#")]
    if not numbered:
        raise S2RError(f"{path}: no header line (only comments or empty)")
    reader = csv.reader(io.StringIO("\n".join(line for _, line in numbered)), delimiter=config.delimiter)
    rows = list(reader)
    header = [h.strip() for h in rows[0]]
    index = {}
    for name, col in config.mapping.items():
        if col not in header:
            raise S2RError(f"{path}: column {col!r} (for {name}) is not in the header; "
                           f"columns: {', '.join(header)}")
        index[name] = header.index(col)
    data = rows[1:]
    lines = np.array([n for n, _ in numbered[1:]], dtype=int)
    n = len(data)
    if n == 0:
        raise S2RError(f"{path}: no data rows after the header")
    cols: dict[str, np.ndarray] = {}
    for name, j in index.items():
        col = config.mapping[name]
        out = np.empty(n)
        for r, row in enumerate(data):
            if j >= len(row):
                raise S2RError(f"{path}: row {r + 1} (line {lines[r]}) has {len(row)} fields, "
                               f"no column {col!r}")
            s = row[j].strip()
            if s == "" and name not in REQUIRED:
                out[r] = math.nan
                continue
            try:
                v = float(s)
            except ValueError:
                raise S2RError(f"{path}: row {r + 1} (line {lines[r]}), column {col!r}: "
                               f"value {s!r} is not a number") from None
            if not math.isfinite(v) and name in REQUIRED:
                raise S2RError(f"{path}: row {r + 1} (line {lines[r]}), column {col!r}: "
                               f"value {s!r} is not finite")
            out[r] = v
        sign = config.signs.get(name, 1.0)
        scale = config.scales.get(name, 1.0)
        offset = config.offsets.get(name, 0.0)
        cols[name] = sign * scale * out + offset
    t = cols["time"]
    if np.any(t < 0):
        r = int(np.argmax(t < 0))
        raise S2RError(f"{path}: row {r + 1} (line {lines[r]}), column {config.mapping['time']!r}: "
                       f"time {t[r]:g} s is negative; shift it with --offset time=SECONDS")
    if np.any(t > MAX_TIME_S):  # log times are int64 nanoseconds
        r = int(np.argmax(t > MAX_TIME_S))
        raise S2RError(f"{path}: row {r + 1} (line {lines[r]}), column {config.mapping['time']!r}: "
                       f"time {t[r]:g} s is beyond a log's {MAX_TIME_S:g} s (int64 nanoseconds); check --scale "
                       "time and --offset time")
    return Table(path=path, columns=MappingProxyType(cols), lines=lines)


# --- conversion -------------------------------------------------------------------


def unit_checks(table: Table, config: ImportConfig) -> list:
    """The data checks (``logio.checks.check_values``) of one table's converted columns,
    each naming the CSV column in its field."""
    cols = table.columns
    half = config.rig.get("track_half_length_m")
    try:
        half = float(half) if half is not None else None
    except ValueError:
        half = None
    found = check_values(str(table.path), t=[cols["time"]], x=cols["x"], theta=cols["theta"], u=cols["u"],
                         track_half_length=half)
    return [p._replace(field=f"{p.field} (column {config.mapping[p.field]!r})") for p in found]


def convert_csv(path: Path, out: Path, config: ImportConfig, *, table: Table | None = None) -> ImportResult:
    """Convert one CSV (``config`` resolved and validated) into ``out`` (``table``: the
    CSV already read with ``read_csv``)."""
    table = table if table is not None else read_csv(path, config)
    cols = table.columns
    t = cols["time"]
    n = t.size
    warnings = []
    back = int(np.count_nonzero(np.diff(t) < 0))
    if back:
        warnings.append(f"{path}: time goes backwards {back} times (rows kept in file order)")
    dup = int(np.count_nonzero(np.diff(t) == 0))
    if dup:
        warnings.append(f"{path}: {dup} rows repeat the previous row's time")
    u = cols["u"]
    warnings.extend(p.line() for p in unit_checks(table, config))
    checks = check_signs(t, cols["x"], cols["theta"], u) if config.check_signs else ()
    for c in checks:
        if c.verdict == CONTRADICTS:
            warnings.append(f"{path}: sign check: {c.message}")
    extra_names = [k for k in cols if k not in REQUIRED]
    rig = dict(config.rig)
    rig.update({
        "source_file": path.name,
        "imported_by": "s2r-sysid log import",
        "import_map": ",".join(f"{k}={v}" for k, v in config.mapping.items()),
        "import_sign": ",".join(f"{k}={v:g}" for k, v in config.signs.items()),
        "import_scale": ",".join(f"{k}={v:g}" for k, v in config.scales.items()),
        "import_offset": ",".join(f"{k}={v!r}" for k, v in config.offsets.items()),
    })
    if config.preset:
        rig["import_preset"] = config.preset
    if checks:
        rig["import_sign_check"] = ";".join(f"{c.quantity}:{c.test}:{c.verdict}" for c in checks)
    t_ns = np.round(t * 1e9).astype(np.int64)
    w = LogWriter(out, rig=rig)
    try:  # the CSV is still there: a failed import leaves no unfinished NAME.partial
        w.start_episode(int(t_ns[0]), "import")
        xs, ths = cols["x"], cols["theta"]
        extras = [(k, cols[k]) for k in extra_names]
        for r in range(n):
            tn = int(t_ns[r])
            fields = {k: float(v[r]) for k, v in extras}
            w.measurement(tn, float(xs[r]), float(ths[r]), **fields)
            w.command(tn, float(u[r]))
        w.end_episode(int(t_ns[-1]), "end_of_recording")
        w.close()
    except BaseException:
        with contextlib.suppress(Exception):
            w.abort()
        with contextlib.suppress(OSError):
            os.unlink(w.partial_path)
        raise
    return ImportResult(source=path, out=out, rows=n, duration_s=float(t[-1] - t[0]),
                        checks=checks, warnings=tuple(warnings))


#: The resolved config that ``log import`` writes beside the logs.
IMPORT_CONFIG = "import.config.json"


def run_import(config: ImportConfig) -> tuple[ImportResult, ...]:
    """Convert every CSV of ``config`` into ``config.out/<stem>.mcap``. The output paths
    are checked first: an existing log is refused unless ``config.force``."""
    cfg = config.resolved()
    cfg.validate()
    if not cfg.csvs:
        raise S2RError("no CSV files given")
    stems: dict[str, Path] = {}
    for p in cfg.csvs:
        check_input_file(p, what="CSV")
        if p.stem in stems:
            raise S2RError(f"{p}: same name as {stems[p.stem]}; both would write {p.stem}.mcap")
        stems[p.stem] = p
    check_output_dir(cfg.out, option="--out", inputs=cfg.csvs, files=[f"{stem}.mcap" for stem in stems],
                     force=cfg.force, force_flag="--force", keep_existing=True)
    check_output_file(cfg.out / IMPORT_CONFIG, option="--out", inputs=cfg.csvs, probe=False)
    tables = [read_csv(p, cfg) for p in cfg.csvs]
    if cfg.check_units:  # every CSV is checked before anything is written
        for table in tables:
            enforce(unit_checks(table, cfg), fix_hint="", force_hint="; --no-unit-check to import it anyway")
    targets = [cfg.out / f"{p.stem}.mcap" for p in cfg.csvs]
    with no_leftovers(cfg.out, files=targets):  # a failed import leaves no folder and none of its logs
        try:
            cfg.out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise S2RError(f"--out {cfg.out}: cannot create the folder: {exc.strerror}") from None
        results = []
        for p, table, target in zip(cfg.csvs, tables, targets):
            results.append(convert_csv(p, target, cfg, table=table))
    return tuple(results)



__all__ = [
    "INI", "ImportConfig", "ImportPreset", "ImportResult",
    "convert_csv", "get_import_preset", "parse_numbers", "parse_pairs",
    "read_csv", "run_import", "unit_checks",
]
