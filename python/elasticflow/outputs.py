"""Output files that never destroy data.

- :func:`check_output` runs **before** the work of a command: it refuses a path that is a
  directory, a device or anything else that is not a regular file, a path that is one of the
  command's inputs or other outputs, and a folder that cannot be written (it probes by creating
  and removing a temporary file there).
- :func:`write_output` writes through a symbolic link to its target (never replacing the link),
  refuses anything that is not a regular file or a new path, and replaces the file atomically
  (temporary file in the same folder, ``fsync``, rename), so a crash never leaves half a report.
- :func:`json_text` writes non-finite floats as ``null``, so a report is always valid JSON.
- :func:`distinct_outputs` refuses two outputs of one command that are the same file.
- :func:`writing` turns an ``OSError`` of a write (a full disk above all) into one line that
  names the file; :func:`check_free_space` refuses a large write up front when it is cheap to
  know that it cannot fit.
- :func:`temp_path` names temporaries with :mod:`tempfile` next to their target, so a
  temporary can never be a user's file.
- :func:`write_marker` / :func:`owned_kind`: every folder this project writes as a whole (a
  checkpoint folder, a run folder) holds a marker file, :data:`MARKER_FILE`; a command replaces
  or cleans a folder only when the marker says it wrote it, and only with ``--overwrite``.
- Files alike: :func:`check_output` refuses an existing file unless ``overwrite`` (the
  command's ``--overwrite``), and even then unless the file carries this project's signature
  (:func:`written_by_elasticflow`): a JSON report whose first key is ``written_by``
  (:func:`report_text`), a PNG whose ``Software`` text is ``elasticflow``, an MCAP log whose
  header names the ``elasticflow/`` library, an HDF5 file whose root attribute ``written_by``
  says so, an exported model (``extra/elasticflow.json`` in its zip) and a one-file checkpoint
  (``elasticflow`` in its safetensors header).

Every refusal is an :class:`elasticflow.checks.InputError` naming the argument.
"""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import re
import shutil
import stat
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

from elasticflow.checks import InputError

__all__ = [
    "MARKER_FILE",
    "OutputError",
    "check_free_space",
    "check_output",
    "distinct_outputs",
    "json_text",
    "owned_kind",
    "report_text",
    "temp_path",
    "write_marker",
    "write_output",
    "writing",
    "written_by_elasticflow",
]

#: The file that marks a folder as written by ElasticFlow (a checkpoint or a run folder).
MARKER_FILE = ".elasticflow"
MARKER_FORMAT = "elasticflow-output-v1"
_MARKER_MAX_BYTES = 4096
_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)


class OutputError(InputError):
    """An output that could not be written (full disk, I/O error); the message names the file
    and ends in what went wrong, e.g. ``no space left on device``."""


def describe_os_error(e: OSError) -> str:
    """``e`` in words: ``no space left on device`` for ENOSPC / EDQUOT, else its strerror."""
    if e.errno in _NO_SPACE:
        return "no space left on device"
    return (e.strerror or str(e) or type(e).__name__).lower()


@contextlib.contextmanager
def writing(name: str, path: str | Path) -> Iterator[None]:
    """Runs a write to ``path``; an ``OSError`` inside becomes one :class:`OutputError` line,
    ``NAME: cannot write PATH: no space left on device``. The caller removes its temporaries
    (the writers of this module do, on any exception)."""
    try:
        yield
    except OutputError:
        raise
    except OSError as e:
        raise OutputError(f"{name}: cannot write {path}: {describe_os_error(e)}") from None


def check_free_space(name: str, path: str | Path, nbytes: int) -> None:
    """Refuses, before the work, a write of about ``nbytes`` that the disk holding ``path``
    (or its nearest existing folder) cannot take. A file system that does not report its
    free space is not refused here; :func:`writing` still reports a write that fails."""
    folder = Path(path) if Path(path).is_dir() else _nearest_folder(Path(path))
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return
    if free < nbytes:
        raise OutputError(
            f"{name}: cannot write {path}: no space left on device "
            f"(needs about {_size(nbytes)}, {_size(free)} free)"
        )


def _size(nbytes: int) -> str:
    """A byte count in words: ``512 B``, ``3.2 kB``, ``8.1 MB``, ``2.0 GB``."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if nbytes >= scale:
            return f"{nbytes / scale:.1f} {unit}"
    return f"{nbytes} B"


def temp_path(target: str | Path, *, folder: bool = False, suffix: str = ".tmp") -> Path:
    """A new, empty temporary file (or folder) next to ``target``, named by :mod:`tempfile`
    (``.NAME.XXXXXXXX.tmp``) so it can never be an existing file. The caller renames it into
    place or removes it."""
    t = Path(target)
    prefix = f".{t.name}."
    if folder:
        return Path(tempfile.mkdtemp(prefix=prefix, suffix=suffix, dir=t.parent))
    fd, name = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=t.parent)
    os.close(fd)
    return Path(name)


def write_marker(folder: str | Path, kind: str) -> None:
    """Writes :data:`MARKER_FILE` into ``folder``: it was written by ElasticFlow as a ``kind``
    (``"checkpoint"``, ``"run"``)."""
    text = json.dumps({"format": MARKER_FORMAT, "kind": kind})
    (Path(folder) / MARKER_FILE).write_text(text + "\n", encoding="utf-8")


def owned_kind(folder: str | Path) -> str | None:
    """The ``kind`` of an ElasticFlow folder (its marker file), or None when ``folder`` is
    not a real folder (a link is never owned) or holds no valid marker."""
    f = Path(folder)
    m = f / MARKER_FILE
    try:
        if f.is_symlink() or not f.is_dir() or m.is_symlink() or not m.is_file():
            return None
        if m.stat().st_size > _MARKER_MAX_BYTES:
            return None
        d = json.loads(m.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if not isinstance(d, dict) or d.get("format") != MARKER_FORMAT:
        return None
    kind = d.get("kind")
    return kind if isinstance(kind, str) else None


#: The ``written_by`` value of every JSON report, PNG ``Software`` text and HDF5 attribute.
WRITTEN_BY = "elasticflow"
_HEAD_BYTES = 1 << 16
_JSON_SIGNATURE = re.compile(rb'\A\s*\{\s*"written_by"\s*:\s*"elasticflow')


def report_text(obj: dict[str, Any], command: str, indent: int | None = 1) -> str:
    """A JSON report (:func:`json_text`) whose first key, ``written_by``, names this project
    and the command (``"elasticflow eval"``): the signature that lets ``--overwrite`` replace
    it later."""
    return json_text({"written_by": f"{WRITTEN_BY} {command}", **obj}, indent=indent)


def written_by_elasticflow(path: str | Path) -> bool:
    """Whether the regular file at ``path`` carries this project's signature (the formats of
    the module docstring); reads at most its first 64 kB, or its zip directory."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            head = f.read(_HEAD_BYTES)
    except OSError:
        return False
    if _JSON_SIGNATURE.match(head):
        return True
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        return b"tEXtSoftware\x00" + WRITTEN_BY.encode() in head
    if head.startswith(b"\x89MCAP0\r\n"):
        return _mcap_library(head).startswith("elasticflow/")
    if head.startswith(b"\x89HDF\r\n\x1a\n"):
        return _hdf5_written_by(p)
    if head.startswith(b"PK"):
        return _zip_has_metadata(p)
    return _safetensors_signed(head)


def _mcap_library(head: bytes) -> str:
    """The ``library`` string of an MCAP header record (opcode 0x01 after the magic)."""
    try:
        if head[8] != 0x01:
            return ""
        at = 17  # magic (8), opcode (1), record length (8)
        n = int.from_bytes(head[at : at + 4], "little")
        at += 4 + n  # the profile string
        n = int.from_bytes(head[at : at + 4], "little")
        return head[at + 4 : at + 4 + n].decode("utf-8")
    except (IndexError, UnicodeDecodeError):
        return ""


def _hdf5_written_by(p: Path) -> bool:
    try:
        import h5py  # type: ignore[import-untyped]

        with h5py.File(p, "r") as f:
            value = f.attrs.get("written_by", "")
    except Exception:  # h5py raises OSError, KeyError, ... on a damaged file: not ours
        return False
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    return isinstance(value, str) and value.startswith(WRITTEN_BY)


def _zip_has_metadata(p: Path) -> bool:
    import zipfile

    try:
        with zipfile.ZipFile(p) as z:
            return any(n.endswith("extra/elasticflow.json") for n in z.namelist())
    except (zipfile.BadZipFile, OSError, ValueError):
        return False


def _safetensors_signed(head: bytes) -> bool:
    n = int.from_bytes(head[:8], "little") if len(head) >= 8 else 0
    if not 2 <= n <= len(head) - 8:
        return False
    try:
        header = json.loads(head[8 : 8 + n])
    except (ValueError, UnicodeDecodeError):
        return False
    meta = header.get("__metadata__") if isinstance(header, dict) else None
    return isinstance(meta, dict) and "elasticflow" in meta


def _same(a: Path, b: Path) -> bool:
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
    except OSError:
        pass
    return os.path.realpath(a) == os.path.realpath(b)


def _inside(path: Path, folder: Path) -> bool:
    try:
        Path(os.path.realpath(path)).relative_to(os.path.realpath(folder))
    except ValueError:
        return False
    return True


def _held_by(path: Path, folder: Path) -> bool:
    """Whether ``path`` is inside ``folder``, or is (through a link) one of the files the
    folder holds: a folder of links, such as the packaged default policy's, holds its
    targets."""
    if _inside(path, folder):
        return True
    try:
        entries = list(folder.iterdir())
    except OSError:
        return False
    return any(_same(path, e) for e in entries if e.is_file())


def _nearest_folder(path: Path) -> Path:
    p = Path(os.path.realpath(path)).parent
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_output(
    name: str,
    path: str | Path,
    *,
    inputs: Iterable[str | Path | None] = (),
    outputs: Iterable[str | Path | None] = (),
    folder: bool = False,
    overwrite: bool = False,
) -> Path:
    """Checks, before any work, that ``path`` can receive an output; returns it as a ``Path``.

    Refused: an existing directory (unless ``folder``), an existing path that is not a regular
    file (a device, a FIFO, a socket, or a link to one), a path equal to (or, for a folder
    output, holding) one of ``inputs`` or ``outputs``, a path inside an input folder, and a
    path whose folder cannot be written. Missing parent folders are fine (the writer creates
    them) if the nearest existing ancestor can be written. An existing file is refused unless
    ``overwrite``, and with it unless :func:`written_by_elasticflow` recognises it (an existing
    folder output is the caller's to check: its marker, :func:`owned_kind`).
    """
    p = Path(path)
    inputs, outputs = list(inputs), list(outputs)
    if str(path) == "":
        raise InputError(f"{name}: empty path")
    if p.exists():  # follows links; a dangling link is a new path (its target is created)
        try:
            mode = os.stat(p).st_mode
        except OSError as e:
            raise InputError(f"{name}: cannot use {p}: {e.strerror}") from None
        if stat.S_ISDIR(mode):
            if not folder:
                raise InputError(f"{name}: {p} is a directory, not a file")
        elif not stat.S_ISREG(mode):
            raise InputError(f"{name}: {p} is not a regular file (a device, FIFO or socket?)")
    for other in [*inputs, *outputs]:
        if other is None or str(other) == "":
            continue
        o = Path(other)
        role = "input" if other in inputs else "output"
        if _same(p, o) or (folder and _inside(o, p)):
            raise InputError(f"{name}: {p} is also this command's {role} {o}")
        if other in inputs and o.is_dir() and _held_by(p, o):
            raise InputError(f"{name}: {p} is inside this command's input {o}")
    # a command's option (--log) says --overwrite; a Python argument (log) says overwrite=True
    flag = "--overwrite" if name.startswith("-") else "overwrite=True"
    if p.is_file() and not overwrite:
        raise InputError(f"{name}: {p} exists; pass {flag} to replace it")
    if p.is_file() and not written_by_elasticflow(p):
        raise InputError(
            f"{name}: {p} exists and is not an ElasticFlow output (it carries no ElasticFlow "
            f"signature); not replaced, even with {flag}"
        )
    parent = _nearest_folder(p) if not p.is_dir() else Path(os.path.realpath(p))
    if not parent.is_dir():
        raise InputError(f"{name}: {parent} is not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".elasticflow-probe-", dir=parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise InputError(f"{name}: cannot write in {parent}: {e.strerror}") from None
    return p


def write_output(path: str | Path, data: str | bytes, name: str = "output") -> Path:
    """Writes ``data`` to ``path`` atomically, through a symbolic link; returns the real path.

    The file is written next to its target and renamed over it, so readers see the old or the
    new content, never half of it. Anything at ``path`` other than a regular file (or a link
    to one) is refused, never replaced.
    """
    p = Path(path)
    real = Path(os.path.realpath(p))
    if real.exists():
        mode = os.stat(real).st_mode
        if not stat.S_ISREG(mode):
            kind = "a directory" if stat.S_ISDIR(mode) else "not a regular file"
            raise InputError(f"{name}: {p} is {kind}; nothing was written")
    with writing(name, p):
        real.parent.mkdir(parents=True, exist_ok=True)
    raw = data.encode() if isinstance(data, str) else data
    with writing(name, p):
        tmp = temp_path(real)
        try:
            with open(tmp, "wb") as f:
                f.write(raw)
                f.flush()
                os.fsync(f.fileno())
            if real.exists():
                os.chmod(tmp, stat.S_IMODE(os.stat(real).st_mode))
            else:
                os.chmod(tmp, 0o666 & ~_umask())
            os.replace(tmp, real)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    return real


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _finite(obj: Any) -> Any:
    if hasattr(obj, "tolist") and hasattr(obj, "dtype"):  # numpy arrays and scalars
        obj = obj.tolist()
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    return str(obj)  # paths and other objects, by their text


def json_text(obj: Any, indent: int | None = 1) -> str:
    """``obj`` as strict JSON: NaN and infinities become ``null`` (``json.dumps`` would write
    the invalid tokens ``NaN`` / ``Infinity``), numpy values become numbers and lists, other
    objects (paths) their text. With ``indent``, objects are indented and a list that holds no
    object is written on one line (a list of 500 successes or of a hand path's points is one
    line, not 500: a third of the bytes)."""
    clean = _finite(obj)
    if indent is None:
        return json.dumps(clean, allow_nan=False)
    return _indented(clean, indent, 0)


def _indented(obj: Any, indent: int, level: int) -> str:
    pad = " " * (indent * (level + 1))
    if isinstance(obj, dict) and obj:
        items = [f"{pad}{json.dumps(k)}: {_indented(v, indent, level + 1)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + "\n" + " " * (indent * level) + "}"
    if isinstance(obj, list) and any(isinstance(v, dict) for v in obj):
        items = [pad + _indented(v, indent, level + 1) for v in obj]
        return "[\n" + ",\n".join(items) + "\n" + " " * (indent * level) + "]"
    return json.dumps(obj, allow_nan=False)


def png_bytes(fig: Any, dpi: int = 120) -> bytes:
    """A matplotlib figure as a PNG carrying this project's ``Software`` signature, its
    colours reduced to a 256-colour palette (a plot of flat colours looks the same; the file
    is about a third of the size)."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return small_png(Image.open(io.BytesIO(buf.getvalue())))


def small_png(image: Any) -> bytes:
    """``image`` (PIL) as a 256-colour PNG with the ``Software`` text :data:`WRITTEN_BY`."""
    import io

    from PIL import PngImagePlugin

    info = PngImagePlugin.PngInfo()
    info.add_text("Software", WRITTEN_BY)
    out = io.BytesIO()
    image.convert("RGB").quantize(colors=256).save(out, format="PNG", optimize=True, pnginfo=info)
    return out.getvalue()


def distinct_outputs(pairs: Sequence[tuple[str, str | Path | None]]) -> None:
    """Refuses two outputs of one command at the same path (``--log X --json X``)."""
    seen: list[tuple[str, Path]] = []
    for name, path in pairs:
        if path is None:
            continue
        for other_name, other in seen:
            if _same(Path(path), other):
                raise InputError(f"{name}: {path} is also the {other_name} output")
        seen.append((name, Path(path)))
