"""Output paths: checked before the work, never an input, written atomically.

Every command checks its output paths *before* it computes anything, and refuses with one
line (``S2RError``) when an output

* is one of its inputs (symlinks resolved): ``log info X.mcap --json X.mcap``;
* is an existing recording (an MCAP file): only the commands that write logs replace
  one, and only with ``--force``;
* cannot be written: under ``/proc`` or ``/sys``, a folder where a file is wanted (or a
  file where a folder is wanted), below a file, or on a read-only or full file system
  (a probe file is created and removed in the nearest existing folder).

Results are then written with :func:`atomic_write`: to a temporary name in the same
folder, flushed to disk, and renamed over the target (``os.replace``). A crash or a
Ctrl-C leaves the old file as it was, never half a result over it.

Two outputs of one command never share a path (``check_distinct_outputs``): ``compare
--json X --plots X`` or ``study --json DIR/trials.jsonl`` is refused before the work. The
resolved config of an output ``NAME.ext`` goes to ``NAME.ext.config.json`` (``sidecar``):
a name no other command's output takes, so ``render b.mcap --out b.gif`` leaves the log's
own ``b.mcap.config.json`` alone. Sidecars are checked as outputs are.

``check_input_file``, ``existing_files`` and ``default_run_dir`` are the input- and
folder-name helpers every command shares: an input that is a folder, a FIFO or a name too
long for the file system is named as such, not as "not found".
"""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from datetime import datetime, timezone
from pathlib import Path

from s2r_sysid.errors import S2RError

#: The first bytes of every MCAP file: such a file is a recording.
MCAP_MAGIC = b"\x89MCAP"
#: Pseudo file systems no result belongs in.
SYSTEM_DIRS = ("/proc", "/sys")
#: Suffix of a log that its writer has not finished (see ``logio.writer``).
PARTIAL_SUFFIX = ".partial"

_UMASK = os.umask(0)
os.umask(_UMASK)


def _resolved(path: str | os.PathLike) -> Path:
    return Path(os.path.realpath(os.path.abspath(os.fspath(path))))


def same_path(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """True when ``a`` and ``b`` name the same file (symlinks and hard links resolved)."""
    try:
        return os.path.samefile(a, b)
    except OSError:
        return _resolved(a) == _resolved(b)


def is_recording(path: str | os.PathLike) -> bool:
    """True when ``path`` is a file that starts like an MCAP log."""
    try:
        with open(path, "rb") as f:
            return f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    except OSError:
        return False


def partial_path(path: str | os.PathLike) -> Path:
    """``NAME.partial`` beside ``NAME``: where an unfinished log is written."""
    p = Path(path)
    return p.with_name(p.name + PARTIAL_SUFFIX)


def _under_system_dir(path: Path) -> str | None:
    r = _resolved(path)
    for s in SYSTEM_DIRS:
        if r == Path(s) or Path(s) in r.parents:
            return s
    return None


def _label(option: str | None, path) -> str:
    return f"{option} {path}" if option else str(path)


def _nearest_folder(path: Path, label: str) -> Path:
    """The nearest existing ancestor of ``path``; a one-line error if it is not a folder."""
    q = Path(os.path.abspath(os.fspath(path))).parent
    while not q.exists():
        if q.is_symlink():
            raise S2RError(f"{label}: {q} is a broken symbolic link")
        q = q.parent
    if not q.is_dir():
        raise S2RError(f"{label}: {q} is a file, not a folder")
    return q


def _probe(folder: Path, label: str) -> None:
    """Create and remove a file in ``folder``: a one-line error if that fails."""
    try:
        fd, name = tempfile.mkstemp(dir=folder, prefix=".s2r-probe-")
    except OSError as exc:
        why = "read-only file system" if exc.errno == errno.EROFS else (exc.strerror or str(exc))
        raise S2RError(f"{label}: cannot write in {folder}: {why}") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(name)


def check_not_input(path: str | os.PathLike, inputs: Iterable[str | os.PathLike], *,
                    option: str | None = None) -> None:
    """Refuse an output ``path`` that is one of ``inputs``."""
    for inp in inputs:
        if same_path(path, inp):
            what = "" if str(inp) == str(path) else f" ({inp})"
            raise S2RError(f"{_label(option, path)}: is an input{what}; an output must not overwrite an input")


#: The longest name of one path component, bytes (Linux and macOS file systems), and of a whole path.
NAME_MAX = 255
PATH_MAX = 4096


def check_name_length(path: str | os.PathLike, *, label: str | None = None) -> Path:
    """A one-line error when a component of ``path`` is longer than the file system takes
    (``NAME_MAX`` bytes), or the whole path longer than ``PATH_MAX``: the name the system
    would refuse with ``OSError: File name too long``."""
    p = Path(path)
    label = label or str(path)
    raw = os.fsencode(os.fspath(path))
    if len(raw) >= PATH_MAX:
        raise S2RError(f"{_short(label)}: path too long ({len(raw)} bytes; the limit is {PATH_MAX - 1})")
    for part in p.parts:
        n = len(os.fsencode(part))
        if n > NAME_MAX:
            raise S2RError(f"{_short(label)}: file name too long ({n} bytes; the limit is {NAME_MAX}): "
                           f"{_short(part)}")
    return p


def _short(text: str, keep: int = 60) -> str:
    text = str(text)
    return text if len(text) <= 2 * keep else f"{text[:keep]}...{text[-keep:]}"


def check_input_file(path: str | os.PathLike, *, what: str = "input", option: str | None = None) -> Path:
    """``Path(path)`` if it is an existing regular file (symlinks followed), else one line
    saying what it is instead: not found, a folder, not a regular file (a FIFO, a device),
    a name too long. ``what``: e.g. "log" (``LOG: log file not found``)."""
    label = _label(option, path)
    if not os.fspath(path):
        raise S2RError(f"{option or what}: empty file name")
    p = check_name_length(path, label=label)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise S2RError(f"{label}: {what} file not found") from None
    except NotADirectoryError:
        raise S2RError(f"{label}: {what} file not found (a part of the path is a file, not a folder)") from None
    except OSError as exc:
        raise S2RError(f"{label}: cannot read the {what} file: {exc.strerror or exc}") from None
    import stat

    if stat.S_ISDIR(st.st_mode):
        raise S2RError(f"{label}: is a folder, not a {what} file")
    if not stat.S_ISREG(st.st_mode):
        raise S2RError(f"{label}: is not a regular file (a FIFO, socket or device); give a {what} file")
    return p


def _check_place(path, *, option: str | None, inputs, what: str) -> Path:
    """The checks every output shares: a name, not too long, not a system folder, not an input."""
    if not os.fspath(path):
        raise S2RError(f"{option or 'output'}: empty {what} name")
    p = check_name_length(path, label=_label(option, path))
    system = _under_system_dir(p)
    if system:
        raise S2RError(f"{_label(option, path)}: {system} is not a place for output files")
    check_not_input(p, inputs, option=option)
    return p


def check_output_file(path: str | os.PathLike, *, option: str | None = None,
                      inputs: Iterable[str | os.PathLike] = (), force: bool = False,
                      force_flag: str | None = None, keep_existing: bool = False,
                      probe: bool = True) -> Path:
    """Check, before any work, that the file ``path`` can be written as an output.

    Refused with one line naming ``option`` and the path: an input, a folder, not a
    regular file, under ``/proc`` or ``/sys``, below a file, not writable, an existing
    recording (unless ``force``), any existing file when ``keep_existing`` (unless
    ``force``). ``force_flag``: the option that sets ``force`` (named in the message; a
    command without one says to remove the file). Returns ``Path(path)``."""
    inputs = tuple(inputs)
    p = _check_place(path, option=option, inputs=inputs, what="file")
    label = _label(option, path)
    if p.is_dir():
        raise S2RError(f"{label}: is a folder; give a file name")
    if p.exists() and not p.is_file():
        raise S2RError(f"{label}: exists and is not a regular file")
    if p.is_file() and not force and (keep_existing or is_recording(p)):
        what = "an existing recording" if is_recording(p) else "exists"
        how = f"give {force_flag} to replace it" if force_flag else "remove it first or choose another name"
        raise S2RError(f"{label}: {what}; refusing to overwrite it ({how})")
    if probe:
        _probe(_nearest_folder(p, label), label)
    return p


def check_output_dir(path: str | os.PathLike, *, option: str | None = None,
                     inputs: Iterable[str | os.PathLike] = (), files: Sequence[str] = (),
                     force: bool = False, force_flag: str | None = None,
                     keep_existing: bool = False) -> Path:
    """Check, before any work, that ``path`` can be (or be created as) an output folder
    into which the ``files`` (names) will be written; see ``check_output_file``."""
    inputs = tuple(inputs)
    d = _check_place(path, option=option, inputs=inputs, what="folder")
    label = _label(option, path)
    if d.exists() and not d.is_dir():
        raise S2RError(f"{label}: is a file, not a folder")
    _probe(d if d.is_dir() else _nearest_folder(d, label), label)
    inputs = tuple(inputs)
    for name in files:
        check_output_file(d / name, option=option, inputs=inputs, force=force, force_flag=force_flag,
                          keep_existing=keep_existing, probe=False)
    return d


def file_mode(target: Path) -> int:
    """The permission bits a new output at ``target`` gets: the old file's, else the umask's."""
    try:
        return os.stat(target).st_mode & 0o7777
    except OSError:
        return 0o666 & ~_UMASK


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "w", *, encoding: str | None = "utf-8") -> Iterator:
    """``with atomic_write(path) as f: f.write(...)``: the file appears at ``path`` only
    when the block ends without an exception (temporary name in the same folder, fsync,
    ``os.replace``); otherwise ``path`` keeps its old content and the temporary file is
    removed. A symbolic link at ``path`` is followed. ``mode``: ``"w"`` or ``"wb"``."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_write: mode {mode!r}; expected 'w' or 'wb'")
    target = _resolved(path) if Path(path).is_symlink() else Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    done = False
    try:
        with os.fdopen(fd, mode, encoding=None if "b" in mode else encoding) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, file_mode(target))
        os.replace(tmp, target)
        done = True
    finally:
        if not done:
            with contextlib.suppress(OSError):
                os.unlink(tmp)


@contextlib.contextmanager
def no_leftovers(*folders: str | os.PathLike, files: Iterable[str | os.PathLike] = ()) -> Iterator[None]:
    """A command that fails leaves nothing behind: if the block raises (a refusal, an error,
    Ctrl-C), each of ``folders`` that did not exist when the block began is removed again,
    with the missing parents created for it, as far as they are still empty (a folder with
    a result in it, such as an interrupted study's ``trials.jsonl`` or a checkpoint, is
    kept); so are the ``files`` that did not exist (e.g. a log's ``NAME.partial``)."""
    roots = []
    for f in folders:
        q = Path(os.path.abspath(os.fspath(f)))
        if os.path.lexists(q):
            continue
        while not os.path.lexists(q.parent) and q.parent != q:
            q = q.parent
        roots.append(q)
    new_files = [Path(f) for f in files if not os.path.lexists(f)]
    try:
        yield
    except BaseException:
        for f in new_files:
            with contextlib.suppress(OSError):
                os.unlink(f)
        for root in roots:
            if not root.is_dir() or root.is_symlink():
                continue
            for dirpath, _, _ in sorted(os.walk(root), key=lambda w: -len(Path(w[0]).parts)):
                with contextlib.suppress(OSError):
                    os.rmdir(dirpath)  # only an empty folder goes
        raise


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_write(path, "w") as f:
        f.write(text)
    return Path(path)


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    with atomic_write(path, "wb") as f:
        f.write(data)
    return Path(path)


SIDECAR_SUFFIX = ".config.json"


def sidecar(path: str | os.PathLike, suffix: str = SIDECAR_SUFFIX) -> Path:
    """``NAME.ext.config.json`` beside an output ``NAME.ext``: where a command writes its
    resolved config. The full output name is kept, so the sidecars of ``b.mcap``, ``b.gif``
    and ``b.json`` are three files (earlier versions wrote all three to ``b.config.json``).
    Nothing reads a sidecar back: it is a record for the user."""
    p = Path(path)
    return p.with_name(p.name + suffix)


def check_distinct_outputs(files: Iterable[tuple[str, str | os.PathLike | None]] = (),
                           folders: Iterable[tuple[str, str | os.PathLike | None]] = ()) -> None:
    """Refuse, before the work, two outputs of one command at one path: two ``files``
    (``(option, path)``; ``None`` paths skipped) that are the same file, a file that is also
    one of the ``folders`` or lies above one, or two folders that are the same. A file
    *inside* an output folder is fine unless it is also one of the folder's own files:
    list those among ``files`` (e.g. ``("--plots", DIR / "compare.config.json")``)."""
    fs = [(o, Path(p)) for o, p in files if p is not None and os.fspath(p)]
    ds = [(o, Path(p)) for o, p in folders if p is not None and os.fspath(p)]

    def clash(a, b, why):
        (oa, pa), (ob, pb) = a, b
        same = "" if oa == ob else f" and {ob} {pb}"
        raise S2RError(f"{oa} {pa}{same}: {why}; give each output its own path")

    for i, a in enumerate(fs):
        for b in fs[i + 1:]:
            if same_path(a[1], b[1]):
                clash(a, b, "two outputs of this command would be written to the same file")
        for d in ds:
            rd, ra = _resolved(d[1]), _resolved(a[1])
            if rd == ra or ra in rd.parents:
                clash(a, d, "an output file is also (above) an output folder")
    for i, a in enumerate(ds):
        for b in ds[i + 1:]:
            if same_path(a[1], b[1]):
                clash(a, b, "two output folders of this command are the same folder")


def file_identity(path: str | os.PathLike) -> tuple[int, str]:
    """``(size, content digest)``: the same for a file under any name, link or copy."""
    import hashlib

    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return os.path.getsize(path), h.hexdigest()


def existing_files(paths, *, what: str = "log") -> list[Path]:
    """The given paths as ``Path``s, with a one-line error for one that is missing. A file
    given twice (under any name, or a copy of it) is read once, with a warning: its data
    counted twice would shrink the standard deviations by sqrt(2)."""
    import sys

    paths = list(paths)
    out = []
    seen: dict[tuple[int, str], Path] = {}
    for p in paths:
        q = Path(p)
        try:
            check_input_file(q, what=what)
        except S2RError:
            if not os.path.lexists(q) and len(os.fsencode(q.name)) + len(PARTIAL_SUFFIX) <= NAME_MAX \
                    and partial_path(q).is_file():
                raise S2RError(f"{q}: {what} file not found ({partial_path(q).name} is an unfinished recording "
                               "of it: read it under that name or rename it)") from None
            raise
        if len(paths) > 1:
            first = seen.setdefault(file_identity(q), q)
            if first is not q:
                also = "" if str(first) == str(q) else f" (as {first} and {q}, same content)"
                print(f"s2r-sysid: warning: {first} is given twice{also}: it is read once", file=sys.stderr)
                continue
        out.append(q)
    if not out:
        raise S2RError(f"no {what} files given")
    return out


def disjoint_heldout(logs, heldout) -> None:
    """A one-line error when a ``--heldout`` log is also a training log (the same file
    under any name, or a copy of it): scores on training data are not held out."""
    train = {file_identity(p): p for p in logs} if heldout else {}
    for h in heldout:
        t = train.get(file_identity(h))
        if t is not None:
            same = "" if str(t) == str(h) else f" (as {t}, same content)"
            raise S2RError(f"--heldout {h} is also a training log{same}: a score on training data is not "
                           "held out; give other logs to --heldout, or leave it out")


def default_run_dir(kind: str) -> Path:
    """``runs/<kind>-<UTC timestamp>/``."""
    stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{kind}-{stamp}"


__all__ = [
    "MCAP_MAGIC", "NAME_MAX", "PARTIAL_SUFFIX", "SIDECAR_SUFFIX", "atomic_write", "check_distinct_outputs",
    "check_input_file", "check_name_length", "check_not_input", "check_output_dir", "check_output_file",
    "default_run_dir", "existing_files", "is_recording", "no_leftovers", "partial_path",
    "same_path", "sidecar", "write_bytes", "write_text",
]
