"""Checks of the values a user gives, one rule per option, shared by every command.

An option that several commands take (``--guidance-scale``, ``--nfe``, ``--horizon``,
``--seconds`` ...) is checked here, so every command accepts and refuses the same values with
the same message. Every check raises :class:`InputError` (a ``ValueError``) whose message starts
with the argument's name; the commands print it and exit 2.

Limits (``MAX_*``) bound every count and duration that could make work unbounded. They are far
above any real use and each error states the limit. Output paths are checked by
:mod:`elasticflow.outputs`.
"""

from __future__ import annotations

import math
import unicodedata
from typing import Any

__all__ = [
    "MAX_CONFIG_BYTES",
    "MAX_CONTROL_HZ",
    "MAX_DIFFUSION_STEPS",
    "MAX_GUIDANCE_SCALE",
    "MAX_HORIZON_S",
    "MAX_JSON_DEPTH",
    "MAX_LANGUAGE_DIM",
    "MAX_LATENCY_CALLS",
    "MAX_LATENCY_MS",
    "MAX_NFE",
    "MAX_PARAMETERS",
    "MAX_SECONDS",
    "SHARED_OPTIONS",
    "InputError",
    "add_option",
    "arg_type",
    "check_count",
    "check_float",
    "check_guidance_scale",
    "check_json_depth",
    "check_language_encoder",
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
MAX_GUIDANCE_SCALE = 100.0
#: Policy calls timed for a latency measurement.
MAX_LATENCY_CALLS = 100_000
#: Parameters of a policy network (the paper's DiT has about 150M; 300M float32 weights are
#: 1.2 GB): a config that would build more is refused before anything is allocated.
MAX_PARAMETERS = 300_000_000
#: Token size of the hash language encoder (``hash:DIM``; its table is 4096 x DIM floats).
MAX_LANGUAGE_DIM = 8192
#: Timesteps of the diffusion baseline's discrete schedule (the benchmarks train with 100).
MAX_DIFFUSION_STEPS = 10_000
#: Size of a checkpoint's ``config.json`` (the shipped one is 12 kB).
MAX_CONFIG_BYTES = 1_000_000
#: Nesting depth of a JSON document read from a file (``config.json`` nests 3 deep).
MAX_JSON_DEPTH = 32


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


def check_guidance_scale(name: str, value: Any) -> float:
    """The guidance scale ``w``: finite, ``0 < w <= MAX_GUIDANCE_SCALE`` (1 = no guidance)."""
    return check_float(name, value, low=0.0, low_open=True, high=MAX_GUIDANCE_SCALE)


def arg_type(check: Any, name: str, **limits: Any) -> Any:
    """An argparse ``type=`` that runs ``check(name, text, **limits)`` (:func:`check_float`,
    :func:`check_count`, :func:`check_guidance_scale`); argparse turns a refusal into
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
    "--guidance-scale": (check_guidance_scale, {}),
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


def check_json_depth(name: str, text: str, limit: int = MAX_JSON_DEPTH) -> None:
    """Refuses JSON ``text`` nested deeper than ``limit`` (objects and arrays), before it is
    parsed: one scan over the characters, strings skipped, no recursion, so a document nested
    100,000 deep is an error naming ``name`` rather than a ``RecursionError`` in the decoder."""
    depth, in_string, escaped = 0, False, False
    for i, ch in enumerate(text):
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            if depth > limit:
                raise InputError(
                    f"{name}: nested deeper than {limit} levels (at character {i}); "
                    "not a file this project wrote"
                )
        elif ch in "]}":
            depth -= 1


def check_language_encoder(name: str, spec: Any) -> str:
    """A language encoder spec: ``"minilm"``, ``"hash"``, ``"hash:DIM"`` with ``1 <= DIM <=
    MAX_LANGUAGE_DIM``, or ``"t5:/local/dir"``; returns it. Checked wherever a spec is read
    (config, checkpoint, exported metadata), so the hash table is never sized by a typo."""
    if not isinstance(spec, str) or not spec.strip():
        raise InputError(f"{name}: must be 'minilm', 'hash[:DIM]' or 't5:/local/dir', got {spec!r}")
    kind, sep, arg = spec.strip().partition(":")
    kind = kind.lower()
    if kind == "minilm" and not sep:
        return spec
    if kind == "hash":
        if sep:
            if not arg.strip().isdigit():
                raise InputError(f"{name}: hash:DIM needs an integer DIM, got {spec!r}")
            check_count(name, int(arg), low=1, high=MAX_LANGUAGE_DIM)
        return spec
    if kind == "t5" and arg.strip():
        return spec
    raise InputError(f"{name}: must be 'minilm', 'hash[:DIM]' or 't5:/local/dir', got {spec!r}")


def is_blank_text(text: Any) -> bool:
    """Whether ``text`` is not a string, or holds no visible character: nothing but
    whitespace, control and format characters (category ``Z*`` or ``C*``: a zero-width space,
    U+200B, is one), which no instruction encoder can read as words."""
    if not isinstance(text, str):
        return True
    return all(unicodedata.category(c)[0] in "ZC" for c in text)


def check_instruction(name: str, text: Any) -> str:
    """``text`` if it is an instruction with at least one visible character; a ValueError
    naming ``name`` otherwise (:func:`is_blank_text`)."""
    if is_blank_text(text):
        shown = repr(text) if isinstance(text, str) else type(text).__name__
        raise ValueError(f"{name}: empty instruction ({shown} has no visible character)")
    return str(text)
