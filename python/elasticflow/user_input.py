"""Checks of user input shared by every command, and output files that never destroy data.

One rule per option: an option that several commands take (``--cfg-scale``, ``--nfe``,
``--horizon``, ``--seconds``, output paths ...) is checked here, so every command accepts and
refuses the same values with the same message. Every check raises :class:`InputError` (a
``ValueError``) whose message starts with the argument's name; the commands print it and exit 2.

Output files:

- :func:`check_output` runs **before** the work of a command: it refuses a path that is a
  directory, a device or anything else that is not a regular file, a path that is one of the
  command's inputs or other outputs, and a folder that cannot be written (it probes by creating
  and removing a temporary file there).
- :func:`write_output` writes through a symbolic link to its target (never replacing the link),
  refuses anything that is not a regular file or a new path, and replaces the file atomically
  (temporary file in the same folder, ``fsync``, rename), so a crash never leaves half a report.
- :func:`json_text` writes non-finite floats as ``null``, so a report is always valid JSON.

Limits (``MAX_*``) bound every count and duration that could make work unbounded. They are far
above any real use and each error states the limit.
"""

from __future__ import annotations

import json
import math
import os
import stat
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

__all__ = [
    "MAX_CFG_SCALE",
    "MAX_CONTROL_HZ",
    "MAX_HORIZON_S",
    "MAX_LATENCY_CALLS",
    "MAX_LATENCY_MS",
    "MAX_NFE",
    "MAX_SECONDS",
    "SHARED_OPTIONS",
    "InputError",
    "add_option",
    "arg_type",
    "cfg_scale_check",
    "check_cfg_scale",
    "check_count",
    "check_float",
    "check_output",
    "distinct_outputs",
    "json_text",
    "write_output",
]

#: Network evaluations per chunk (10 for flow matching, 16 for DDIM in the benchmarks).
MAX_NFE = 1000
#: Wall-clock duration of a run or demo, seconds (one week).
MAX_SECONDS = 7 * 24 * 3600.0
#: Control rate, Hz (the Rust ticker's own limit is 1e9; no robot loop runs above 10 kHz).
MAX_CONTROL_HZ = 10_000.0
#: Control horizon of one chunk, seconds.
MAX_HORIZON_S = 60.0
#: Simulated policy latency, milliseconds.
MAX_LATENCY_MS = 60_000.0
#: Guidance scale (the benchmarks sweep 1 to 4).
MAX_CFG_SCALE = 100.0
#: Policy calls timed for a latency measurement.
MAX_LATENCY_CALLS = 100_000


class InputError(ValueError):
    """A value or path given by the user is unusable; the message names the argument."""


def check_float(
    name: str,
    value: Any,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
) -> float:
    """``value`` as a finite float in ``[low, high]`` (``(low, high]`` when ``low_open``)."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a number, got {value!r}") from None
    if isinstance(value, bool) or not math.isfinite(x):
        raise InputError(f"{name}: expected a finite number, got {value!r}")
    if low is not None and (x <= low if low_open else x < low):
        op = ">" if low_open else ">="
        raise InputError(f"{name}: must be {op} {low:g}, got {value!r}")
    if high is not None and x > high:
        raise InputError(f"{name}: must be <= {high:g}, got {value!r}")
    return x


def check_count(name: str, value: Any, *, low: int = 1, high: int | None = None) -> int:
    """``value`` as an int in ``[low, high]`` (bools and non-integral floats are refused)."""
    if isinstance(value, bool):
        raise InputError(f"{name}: expected an integer, got {value!r}")
    if isinstance(value, float):
        if not (math.isfinite(value) and value.is_integer()):
            raise InputError(f"{name}: expected an integer, got {value!r}")
        value = int(value)
    try:
        n = int(value)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected an integer, got {value!r}") from None
    if n < low:
        raise InputError(f"{name}: must be >= {low}, got {value!r}")
    if high is not None and n > high:
        raise InputError(f"{name}: must be <= {high}, got {value!r}")
    return n


def check_cfg_scale(value: Any, name: str = "cfg_scale") -> float:
    """The guidance scale ``w``: finite, ``0 < w <= MAX_CFG_SCALE`` (1 = no guidance)."""
    return check_float(name, value, low=0.0, low_open=True, high=MAX_CFG_SCALE)


def cfg_scale_check(name: str, value: Any) -> float:
    """:func:`check_cfg_scale` with the argument order of :func:`arg_type`."""
    return check_cfg_scale(value, name)


def arg_type(check: Any, name: str, **limits: Any) -> Any:
    """An argparse ``type=`` that runs ``check(name, text, **limits)`` (:func:`check_float`,
    :func:`check_count`, :func:`cfg_scale_check`); argparse turns a refusal into
    ``error: argument NAME: ...`` and exit code 2."""
    import argparse

    def parse(text: str) -> Any:
        try:
            return check(name, text, **limits)
        except InputError as e:
            raise argparse.ArgumentTypeError(str(e).removeprefix(f"{name}: ")) from None

    parse.__name__ = name.lstrip("-").replace("-", "_")  # argparse names the type on errors
    return parse


#: The rule of every option that more than one command takes: ``(check, limits)``.
SHARED_OPTIONS: dict[str, tuple[Any, dict[str, Any]]] = {
    "--cfg-scale": (cfg_scale_check, {}),
    "--nfe": (check_count, {"low": 1, "high": MAX_NFE}),
    "--horizon": (check_float, {"low": 0.0, "low_open": True, "high": MAX_HORIZON_S}),
    "--seconds": (check_float, {"low": 0.0, "low_open": True, "high": MAX_SECONDS}),
    "--control-hz": (check_float, {"low": 0.0, "low_open": True, "high": MAX_CONTROL_HZ}),
    "--latency-ms": (check_float, {"low": 0.0, "high": MAX_LATENCY_MS}),
    "--replan-every": (check_count, {"low": 1, "high": 10_000}),
    "--workers": (check_count, {"low": 0, "high": 1024}),
}


def add_option(parser: Any, flag: str, default: Any, help: str, **limits: Any) -> None:
    """Adds ``flag`` to an argparse ``parser`` with its shared rule (:data:`SHARED_OPTIONS`;
    ``limits`` narrows it for one command, e.g. a shorter ``--seconds``), or, for an option of
    one command, the :func:`check_count` / :func:`check_float` given as ``limits["check"]``."""
    check, rule = SHARED_OPTIONS.get(flag, (limits.pop("check", None), {}))
    if check is None:
        raise KeyError(f"{flag}: not a shared option; pass check=check_count or check_float")
    parser.add_argument(
        flag, type=arg_type(check, flag, **(rule | limits)), default=default, help=help
    )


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
) -> Path:
    """Checks, before any work, that ``path`` can receive an output; returns it as a ``Path``.

    Refused: an existing directory (unless ``folder``), an existing path that is not a regular
    file (a device, a FIFO, a socket, or a link to one), a path equal to (or, for a folder
    output, holding) one of ``inputs`` or ``outputs``, a path inside an input folder, and a
    path whose folder cannot be written. Missing parent folders are fine (the writer creates
    them) if the nearest existing ancestor can be written.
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
        if other in inputs and o.is_dir() and _inside(p, o):
            raise InputError(f"{name}: {p} is inside this command's input {o}")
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
    real.parent.mkdir(parents=True, exist_ok=True)
    raw = data.encode() if isinstance(data, str) else data
    fd, tmp = tempfile.mkstemp(prefix=f".{real.name}.", suffix=".tmp", dir=real.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(raw)
            f.flush()
            os.fsync(f.fileno())
        if real.exists():
            os.chmod(tmp, stat.S_IMODE(os.stat(real).st_mode))
        else:
            os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, real)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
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
    objects (paths) their text."""
    return json.dumps(_finite(obj), indent=indent, allow_nan=False)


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
