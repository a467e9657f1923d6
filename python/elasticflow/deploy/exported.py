"""Loading and calling an exported policy (``elasticflow export``): the deployment side.

:class:`ExportedPolicy` opens a TorchScript (``.pt``), ``torch.export`` (``.pt2``) or
AOTInductor (``.pt2`` package) file written by :func:`elasticflow.deploy.export.export_model`,
reads its metadata, checks it, and runs one policy call per :meth:`~ExportedPolicy.plan`:
observation state in robot units and an instruction in, the
chunk's ``K`` knots in robot units and its horizon ``T`` (seconds) out. Instruction embeddings
come from the language encoder named in the metadata and are computed once per instruction.

Nothing here imports the training code (policy network, objectives, trainer): the network is
the exported graph.
"""

from __future__ import annotations

import json
import math
import threading
import warnings
import zipfile
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from elasticflow.checks import check_guidance_scale, check_instruction, check_language_encoder
from elasticflow.config import RANGES, OperatingPoint, Range
from elasticflow.deploy.native_code import trusted_because
from elasticflow.modeling.states import check_images, check_noise, check_states
from elasticflow.shipped import DEFAULT_EXPORTED, SHIPPED, missing_from_install, shipped_export

__all__ = [
    "DEFAULT_EXPORTED_MODEL",
    "ExportedPolicy",
    "ModelFileError",
    "Plan",
    "foreign_build",
    "resolve_exported_path",
]

EXPORT_FORMAT = "elasticflow-export-v1"  # = elasticflow.deploy.export.EXPORT_FORMAT
METADATA_FILE = "elasticflow.json"

#: The shipped, exported default policy (inside the installed package; :mod:`elasticflow.shipped`).
DEFAULT_EXPORTED_MODEL = DEFAULT_EXPORTED


class ModelFileError(ValueError):
    """The model file is missing, corrupt, foreign, or does not fit what it is used for."""


def resolve_exported_path(spec: str | Path) -> Path:
    """``"default"`` or a shipped name (:data:`elasticflow.shipped.SHIPPED`) -> that shipped
    exported model; anything else must be an existing file. Raises :class:`ModelFileError`
    naming the missing file."""
    shipped = shipped_export(spec)
    if shipped is not None:
        if not shipped.is_file():
            name = "elasticflow-mt50" if str(spec) == "default" else str(spec)
            raise ModelFileError(f"model: {missing_from_install(name, shipped)}")
        return shipped
    p = Path(spec)
    if p.is_dir():
        raise ModelFileError(
            f"model: {p} is a folder (a checkpoint?), not an exported model file; export it "
            f"with `elasticflow export {p} --out FILE.pt`"
        )
    if not p.is_file():
        names = ", ".join(["default", *SHIPPED])
        raise ModelFileError(f"model: no file {p} (the shipped models are {names})")
    return p


def _require_language_packages(path: Path, spec: str) -> None:
    """Refuses, in one line naming the ``pip install``, a model whose language encoder needs a
    package this install lacks (a T5 encoder needs ``transformers``: ``elasticflow[train]``).
    The encoder itself is built at the first instruction; its packages are checked at load,
    without importing them."""
    from elasticflow.modeling.language import missing_language_packages

    missing = missing_language_packages(spec)
    if missing is not None:
        raise ModelFileError(f"model: {path}: {missing}")


@dataclass(frozen=True)
class Plan:
    """One policy call's result: ``knots`` float32 ``[K, D]`` in robot units over
    ``horizon_s`` seconds (knot ``k`` at ``k T / (K - 1)``)."""

    knots: npt.NDArray[np.float32]
    horizon_s: float


def _refuse_pt2_pickles(path: Path, z: zipfile.ZipFile) -> None:
    """Refuses a pt2 archive whose loading could unpickle code, before torch reads it.

    ``torch.export.load`` fully unpickles (no ``weights_only``) weights and constants marked
    ``use_pickle`` and "opaque" objects, and it reads the sample inputs and legacy weight files
    with ``weights_only`` first but falls back to a full unpickle when that fails. So: payloads
    marked as pickled and opaque / custom objects are refused (``elasticflow export`` writes
    plain tensors, stored as raw bytes), and every ``.pt`` member must load with
    ``torch.load(weights_only=True)`` here, which leaves torch no fallback to take.
    """
    import io

    def refuse(why: str) -> ModelFileError:
        return ModelFileError(
            f"model: {path} {why}; ElasticFlow does not load pt2 files whose loading could "
            "unpickle code. Re-export the model with `elasticflow export`"
        )

    for name in z.namelist():
        parts = name.split("/")
        rel = "/".join(parts[1:]) if len(parts) > 1 else name
        base = parts[-1]
        in_payload = rel.startswith(("data/weights/", "data/constants/"))
        if in_payload and base.startswith(("custom_obj", "opaque_obj")):
            raise refuse(f"holds a pickled object ({name})")
        if name.endswith((".pt", ".pkl")):
            try:
                torch.load(io.BytesIO(z.read(name)), map_location="cpu", weights_only=True)
            except Exception as e:
                raise refuse(
                    f"holds a pickled payload that is not plain tensors ({name}: "
                    f"{type(e).__name__})"
                ) from e
        if in_payload and base.endswith(("_weights_config.json", "_constants_config.json")):
            try:
                config = json.loads(z.read(name))
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                raise ModelFileError(f"model: {path}: unreadable {name} ({e})") from e
            entries = config.get("config", {}) if isinstance(config, dict) else {}
            if not isinstance(entries, dict) or any(
                not isinstance(m, dict) or m.get("use_pickle") is not False
                for m in entries.values()
            ):
                raise refuse(f"marks payloads in {name} as pickled")


def _read_metadata(path: Path) -> tuple[str, dict[str, Any]]:
    """``(kind, metadata)`` of an exported file; ``kind``: ``torchscript``, ``pt2`` or ``aoti``."""
    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
            hit = [n for n in names if n.endswith("/extra/" + METADATA_FILE)]
            if not hit:
                raise ModelFileError(
                    f"model: {path} is not an exported ElasticFlow model (no {METADATA_FILE};"
                    " a training checkpoint? export it with `elasticflow export`)"
                )
            meta = json.loads(z.read(hit[0]))
            if any("/data/aotinductor/" in n for n in names):
                kind = "aoti"
            elif any(n.endswith("/models/model.json") for n in names):
                kind = "pt2"
                _refuse_pt2_pickles(path, z)
            else:
                kind = "torchscript"
    except zipfile.BadZipFile as e:
        if path.suffix == ".safetensors":
            raise ModelFileError(
                f"model: {path} is a checkpoint (safetensors), not an exported model; export "
                f"it with `elasticflow export {path} --out FILE.pt`"
            ) from e
        raise ModelFileError(f"model: {path} is not a readable model file ({e})") from e
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ModelFileError(f"model: {path}: unreadable metadata ({e})") from e
    if not isinstance(meta, dict) or meta.get("format") != EXPORT_FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ModelFileError(
            f"model: {path} has metadata format {got!r}, expected {EXPORT_FORMAT!r}"
        )
    if "cfg_scale" in meta and "guidance_scale" not in meta:  # the key's name before 0.1
        meta["guidance_scale"] = meta.pop("cfg_scale")
    for key in ("action_dim", "state_dim", "num_knots", "t_min_s", "t_max_s", "control_hz",
                "language_encoder", "guidance_scale", "norm_stats"):  # fmt: skip
        if key not in meta:
            raise ModelFileError(f"model: {path}: metadata lacks {key!r}")
    _check_metadata(path, meta)
    return kind, meta


#: The ranges of the metadata's numbers: the checkpoint schema's own
#: (:data:`elasticflow.config.RANGES`), so export and load accept the same values.
_META_RANGES: dict[str, Range] = {
    "action_dim": RANGES["model"]["action_dim"],
    "state_dim": RANGES["model"]["state_dim"],
    "num_knots": RANGES["model"]["num_knots"],
    "t_min_s": RANGES["model"]["t_min"],
    "t_max_s": RANGES["model"]["t_max"],
    "control_hz": RANGES["checkpoint"]["control_hz"],
    "guidance_scale": RANGES["objective"]["guidance_scale"],
    "nfe": RANGES["objective"]["nfe"],  # optional: checked when present
}
_META_COUNTS = ("action_dim", "state_dim", "num_knots", "nfe")


def _check_metadata(path: Path, meta: dict[str, Any]) -> None:
    """Refuses metadata the model could not run with, naming the key, before torch loads it
    (``elasticflow export`` runs the same check before it writes a file)."""

    def bad(key: str, why: str) -> ModelFileError:
        return ModelFileError(f"model: {path}: inconsistent metadata: {key} {why}")

    for key, rng in _META_RANGES.items():
        if key not in meta:
            continue
        v = meta[key]
        count = key in _META_COUNTS
        ok = isinstance(v, int if count else int | float) and not isinstance(v, bool)
        if not ok or not (math.isfinite(v) and rng.contains(v)):
            kind = "an integer" if count else "a finite number"
            raise bad(key, f"must be {kind} in {rng}, got {v!r}")
    if meta["t_max_s"] < meta["t_min_s"]:
        raise bad("t_max_s", f"({meta['t_max_s']:g} s) is below t_min_s ({meta['t_min_s']:g} s)")
    if "operating_point" in meta:
        try:
            OperatingPoint.from_dict(meta["operating_point"])
        except ValueError as e:
            raise bad("operating_point", f"is invalid ({e})") from None
    enc = meta["language_encoder"]
    try:
        check_language_encoder("language_encoder", enc)
    except ValueError:
        raise bad("language_encoder", f"must be a language encoder spec, got {enc!r}") from None
    _check_norm_stats(meta["norm_stats"], meta["action_dim"], meta["state_dim"], bad)
    _check_images_meta(meta, bad)


def _check_images_meta(meta: dict[str, Any], bad: Any) -> None:
    """A pixel policy's ``image_keys`` (a non-empty list of names) and ``camera`` (the render
    settings, :class:`elasticflow.benchmark.metaworld.Camera`): both or neither."""
    if ("image_keys" in meta) != ("camera" in meta):
        raise bad("image_keys", "and camera must come together (a pixel policy has both)")
    if "image_keys" not in meta:
        return
    keys = meta["image_keys"]
    if not isinstance(keys, list) or not keys or not all(isinstance(k, str) for k in keys):
        raise bad("image_keys", f"must be a non-empty list of names, got {keys!r}")
    from elasticflow.config import Camera

    try:
        Camera.from_dict(meta["camera"], "camera")
    except ValueError as e:
        raise bad("camera", f"is invalid ({e})") from None


def _check_norm_stats(stats: Any, action_dim: int, state_dim: int, bad: Any) -> None:
    """The metadata's normalisation statistics: lists of the model's sizes, finite numbers,
    ``action_min <= action_max``, ``state_std >= 0``."""
    if not isinstance(stats, dict):
        raise bad("norm_stats", f"must be an object, got {type(stats).__name__}")
    sizes = {"action_min": action_dim, "action_max": action_dim, "state_mean": state_dim,
             "state_std": state_dim}  # fmt: skip
    values: dict[str, np.ndarray] = {}
    for key, n in sizes.items():
        v = stats.get(key)
        if not isinstance(v, list) or len(v) != n:
            got = len(v) if isinstance(v, list) else type(v).__name__
            raise bad(f"norm_stats.{key}", f"must be a list of {n} numbers, got {got}")
        try:
            arr = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            raise bad(f"norm_stats.{key}", "must hold numbers only") from None
        if arr.shape != (n,) or not np.all(np.isfinite(arr)):
            raise bad(f"norm_stats.{key}", "holds NaN, inf or something not a number")
        values[key] = arr
    if np.any(values["action_min"] > values["action_max"]):
        raise bad("norm_stats.action_min", "exceeds action_max")
    if np.any(values["state_std"] < 0):  # 0 for constant state entries (floored in the model)
        raise bad("norm_stats.state_std", "must be >= 0")


#: Member (under the package's root) of an ``aoti`` package that holds its TorchScript export
#: (= elasticflow.deploy.export.TORCHSCRIPT_FALLBACK).
TORCHSCRIPT_FALLBACK = "elasticflow/torchscript.pt"


def _load_fallback(path: Path) -> tuple[Any, Any, Any] | None:
    """``(module, guided, unguided)`` of the TorchScript export inside an ``aoti`` package;
    None for a package without one (written before issue 21)."""
    import io

    with zipfile.ZipFile(path) as z:
        hit = [n for n in z.namelist() if n.endswith("/" + TORCHSCRIPT_FALLBACK)]
        if not hit:
            return None
        data = z.read(hit[0])
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=FutureWarning)
        module = torch.jit.load(io.BytesIO(data), map_location="cpu")  # type: ignore[no-untyped-call]
    return module, module.forward, module.forward_unguided


def foreign_build(meta: dict[str, Any]) -> str | None:
    """Why the native library of an ``aoti`` package with metadata ``meta`` is not for this
    process (another CPU architecture, another torch major.minor), or None."""
    import platform

    machine = meta.get("machine")
    if isinstance(machine, str) and machine != platform.machine():
        return f"compiled for {machine}, this is {platform.machine()}"
    built = str(meta.get("torch", "")).split(".")[:2]
    if len(built) == 2 and built != torch.__version__.split(".")[:2]:
        return f"compiled with torch {meta['torch']}, this is {torch.__version__}"
    isa, here = meta.get("cpu_capability"), torch.backends.cpu.get_cpu_capability()
    if isinstance(isa, str) and _ISA_RANK.get(isa, 99) > _ISA_RANK.get(here, 0):
        return f"compiled for {isa} CPUs, this one has {here}"  # its kernels would not run
    return None


#: torch's CPU vector capabilities, weakest first (``torch.backends.cpu.get_cpu_capability``).
_ISA_RANK = {"DEFAULT": 0, "VSX": 1, "ZVECTOR": 1, "SVE256": 1, "AVX2": 2, "AVX512": 3}


def _load_aoti(path: Path, meta: dict[str, Any], trust_native: bool) -> tuple[Any, Any, Any, str]:
    """``(loader, guided, unguided, backend)`` of an AOTInductor package.

    Its native library runs only where :func:`~elasticflow.deploy.native_code.trusted_because`
    allows it (the shipped package, one compiled on this machine, or ``trust_native``);
    otherwise the package's TorchScript export runs, with a warning.

    The native library is loaded with torch's C++ package loader (no ``torch._inductor``
    import: that costs 1.7 s and 175 MB at start), and a call is its ``boxed_run`` on the six
    input tensors, returning ``[knots, horizon_s]`` (no per-call parsing of the call spec and
    pytree flattening, which ``aoti_load_package``'s wrapper does: 30-60 us). Where the
    library is not for this process (:func:`foreign_build`) or does not load, the package's
    TorchScript export runs instead, with a warning."""
    trusted = trusted_because(path, trust_native)
    if trusted is None:
        fallback = _load_fallback(path)
        if fallback is None:
            raise ModelFileError(
                f"model: {path}: its compiled library is code from a package this machine did"
                " not make, and it carries no TorchScript export to run instead; load it with"
                " trust_native=True (elasticflow run --trust-native) if you trust its source"
            )
        warnings.warn(
            f"model: {path}: running its TorchScript export, not its compiled library (code from"
            " a package this machine did not make); pass trust_native=True (elasticflow run"
            " --trust-native) to run the library if you trust its source",
            RuntimeWarning,
            stacklevel=4,
        )
        return (*fallback, "torchscript (fallback: the compiled library is not trusted)")
    foreign = foreign_build(meta)
    fallback = _load_fallback(path) if foreign is not None else None
    try:
        if fallback is not None:  # without one, the library is tried all the same
            raise RuntimeError(foreign)
        loader = torch._C._aoti.AOTIModelPackageLoader(str(path), "model", False, 1, -1)
    except Exception as e:  # torch raises RuntimeError / OSError variants
        fallback = fallback or _load_fallback(path)
        if fallback is None:
            raise
        why = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
        warnings.warn(
            f"model: {path}: the compiled library did not load ({why}); running its "
            "TorchScript export instead (slower)",
            RuntimeWarning,
            stacklevel=4,
        )
        return (*fallback, "torchscript (fallback: the compiled library did not load)")
    run = loader.boxed_run

    def call(*args: torch.Tensor) -> list[torch.Tensor]:
        return run(list(args))

    return loader, call, call, "aoti"


def _load_graph(
    path: Path, kind: str, meta: dict[str, Any], backend: str, trust_native: bool
) -> tuple[Any, Any, Any, str]:
    """``(module, guided, unguided, backend)`` of an exported file of ``kind`` (see
    :class:`ExportedPolicy` for ``backend`` and ``trust_native``)."""
    if backend == "torchscript" and kind == "pt2":
        raise ModelFileError(f"backend: {path} is a pt2 file, with no TorchScript inside")
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=FutureWarning)
            if kind == "aoti" and backend == "torchscript":
                forced = _load_fallback(path)
                if forced is None:
                    raise ModelFileError(
                        f"backend: {path} carries no TorchScript export (made before it did);"
                        " re-export it"
                    )
                return (*forced, "torchscript (asked for)")
            if kind == "aoti":
                return _load_aoti(path, meta, trust_native)
            if kind == "pt2":
                module = torch.export.load(str(path)).module()
                return module, module, module, kind
            module = torch.jit.load(str(path), map_location="cpu")  # type: ignore[no-untyped-call]
            return module, module.forward, module.forward_unguided, kind
    except ModelFileError:
        raise
    except Exception as e:  # torch raises RuntimeError / various on corrupt archives
        raise ModelFileError(f"model: {path} could not be loaded ({e})") from e


class ExportedPolicy:
    """An exported policy, ready to call from a control loop's inference thread.

    Args:
        path: an exported file (``.pt`` TorchScript or ``.pt2``), ``"default"`` or a shipped
            model's name (:data:`elasticflow.shipped.SHIPPED`).
        guidance_scale: guidance scale ``w`` (default: the export's); ``w = 1`` runs unguided.
        horizon_s: fixed control horizon ``T`` (s) within the model's range; ``None``: the
            model's own choice (elastic horizon head).
        threads: torch intra-op threads for the calls (``None``: leave torch's setting).
        seed: seed of the sampler noise.
        cache_size: distinct instructions whose embeddings are kept (default 256; the least
            recently used is dropped first; :meth:`cache_info` counts hits and misses).
        backend: ``"auto"`` (the file's own format; an ``aoti`` package's compiled library where
            it loads) or ``"torchscript"`` (an ``aoti`` package's TorchScript export, whose
            actions are the eager model's bit for bit; a ``pt2`` file has none and is refused).
        trust_native: run an ``aoti`` package's compiled library even though it was neither
            shipped nor compiled on this machine (:mod:`elasticflow.deploy.native_code`: the
            library is code; without this such a package runs its TorchScript export).

    Raises:
        ModelFileError: missing, corrupt or foreign file, a setting the model cannot take, or a
            language encoder whose packages this install lacks (one line naming the
            ``pip install``: a T5 encoder needs ``elasticflow[train]``).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        guidance_scale: float | None = None,
        horizon_s: float | None = None,
        threads: int | None = None,
        seed: int = 0,
        cache_size: int = 256,
        backend: str = "auto",
        trust_native: bool = False,
    ) -> None:
        if backend not in ("auto", "torchscript"):
            raise ModelFileError(f"backend: must be 'auto' or 'torchscript', got {backend!r}")
        self.path = resolve_exported_path(path)
        self.kind, self.metadata = _read_metadata(self.path)
        m = self.metadata
        #: what runs the calls: the file's own format, or its TorchScript fallback
        self._module, self._guided_fn, self._unguided_fn, self.backend = _load_graph(
            self.path, self.kind, m, backend, trust_native
        )
        self.action_dim = int(m["action_dim"])
        self.state_dim = int(m["state_dim"])
        self.num_knots = int(m["num_knots"])
        self.t_min_s = float(m["t_min_s"])
        self.t_max_s = float(m["t_max_s"])
        self.control_hz = float(m["control_hz"])
        stats = m["norm_stats"]
        self.action_min = np.asarray(stats["action_min"], dtype=np.float32)
        self.action_max = np.asarray(stats["action_max"], dtype=np.float32)
        #: A pixel policy's camera views (``images`` of :meth:`plan`, in this order; empty for
        #: a state policy) and the render settings of its training frames (``None``).
        self.image_keys: tuple[str, ...] = tuple(m.get("image_keys", ()))
        self.camera: dict[str, Any] | None = m.get("camera")
        self.image_size = int(self.camera["size"]) if self.camera else 0
        try:
            w = check_guidance_scale(
                "guidance_scale", m["guidance_scale"] if guidance_scale is None else guidance_scale
            )
        except ValueError as e:
            raise ModelFileError(str(e)) from None
        mismatch = (self.kind == "pt2" or self.backend == "aoti") and (w != 1.0) != bool(
            m.get("guided_entry")
        )
        fallback = _load_fallback(self.path) if mismatch and self.kind == "aoti" else None
        if fallback is not None:  # the compiled entry point is the other one: TorchScript's
            self._module, self._guided_fn, self._unguided_fn = fallback
            self.backend = f"torchscript (fallback: compiled for w = {m['guidance_scale']})"
        elif mismatch:
            have = "guided" if m.get("guided_entry") else "unguided"
            raise ModelFileError(
                f"guidance_scale: this {self.kind} file has only its {have} entry point"
                f" (exported at w = {m['guidance_scale']}); re-export with --guidance-scale {w}"
                " or use TorchScript"
            )
        self.guidance_scale = w
        #: How the model is deployed and was measured (replanning interval, blend steps,
        #: guidance scale); a file exported before operating points were recorded gets a plan
        #: at every step, 4 blend steps and its export's guidance scale.
        self.operating_point = (
            OperatingPoint.from_dict(m["operating_point"])
            if "operating_point" in m
            else OperatingPoint(guidance_scale=float(m["guidance_scale"]))
        )
        if horizon_s is not None:
            if not (math.isfinite(horizon_s) and self.t_min_s <= horizon_s <= self.t_max_s):
                raise ModelFileError(
                    f"horizon: {horizon_s} s is outside the model's range"
                    f" [{self.t_min_s}, {self.t_max_s}] s"
                )
        self.horizon_s = horizon_s
        if threads is not None and (
            isinstance(threads, bool) or not isinstance(threads, int) or not 1 <= threads <= 1024
        ):
            raise ModelFileError(
                f"threads: must be None or an integer in [1, 1024], got {threads!r}"
            )
        self.threads = threads
        self._generator = torch.Generator().manual_seed(seed)
        if isinstance(cache_size, bool) or not isinstance(cache_size, int) or cache_size < 1:
            raise ModelFileError(f"cache_size: must be an integer >= 1, got {cache_size!r}")
        _require_language_packages(self.path, str(m["language_encoder"]))
        self._language: Any = None
        # instruction -> (tokens, mask): a bounded LRU, as the language encoders keep theirs
        self._cache: OrderedDict[str, tuple[torch.Tensor, torch.Tensor]] = OrderedDict()
        self._cache_size = cache_size
        self._cache_hits = self._cache_misses = 0
        self._lock = threading.Lock()
        self._horizon_in = torch.full((1,), -1.0 if horizon_s is None else float(horizon_s))
        self._w = torch.tensor(w)

    # ------------------------------------------------------------------------------------------
    def describe(self) -> dict[str, Any]:
        """Model facts for reports and logs (JSON-able)."""
        m = self.metadata
        return {
            "model": str(self.path),
            "format": self.kind,
            "backend": self.backend,
            "objective": m.get("objective"),
            "nfe": m.get("nfe"),
            "guidance_scale": self.guidance_scale,
            "horizon_s": self.horizon_label,
            "parameters": m.get("parameters"),
            "num_knots": self.num_knots,
            "t_range_s": [self.t_min_s, self.t_max_s],
            "control_hz": self.control_hz,
            "language_encoder": m.get("language_encoder"),
            **(
                {"image_keys": list(self.image_keys), "camera": self.camera}
                if self.image_keys
                else {}
            ),
            "train_steps": m.get("train_steps"),
            "train_commit": m.get("train_commit"),
            "instruction_cache": self.cache_info(),
        }

    def cache_info(self) -> dict[str, int]:
        """The instruction cache: ``size`` (instructions kept), ``maxsize``, ``hits``,
        ``misses`` (instructions encoded)."""
        with self._lock:
            return {"size": len(self._cache), "maxsize": self._cache_size,
                    "hits": self._cache_hits, "misses": self._cache_misses}  # fmt: skip

    def embed(self, instruction: str) -> tuple[torch.Tensor, torch.Tensor]:
        """``(tokens [1, L, E], mask [1, L])`` of an instruction, computed once and kept in a
        least-recently-used cache of ``cache_size`` instructions.

        Raises:
            ValueError: empty instruction.
        """
        check_instruction("instruction", instruction)
        with self._lock:
            hit = self._cache.get(instruction)
            if hit is not None:
                self._cache.move_to_end(instruction)
                self._cache_hits += 1
                return hit
            self._cache_misses += 1
            if self._language is None:
                from elasticflow.modeling.language import make_language_encoder

                # no cache of its own: this policy's cache (below) is the one
                spec = str(self.metadata["language_encoder"])
                self._language = make_language_encoder(spec, cache_size=0)
            tokens, mask = self._language.encode([instruction])
            want = self.metadata.get("lang_dim")
            if want is not None and tokens.shape[-1] != int(want):
                raise ModelFileError(
                    f"model: the language encoder gives {tokens.shape[-1]}-D tokens, the model"
                    f" takes {want}"
                )
            out = (tokens.float().contiguous(), mask.bool().contiguous())
            self._cache[instruction] = out
            if len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
            return out

    def noise(self) -> torch.Tensor:
        """Fresh sampler noise ``z_1`` ``[1, K, D]`` (standard normal, seeded)."""
        return torch.randn(1, self.num_knots, self.action_dim, generator=self._generator)

    def warmup(self, instruction: str, calls: int = 3) -> None:
        """A few calls on a zero state: TorchScript optimises its graph on the first calls
        (those take tens of ms to seconds), so a control loop warms up before its clock starts.
        The sampler's generator is restored afterwards."""
        g = self._generator.get_state()
        frames = None
        if self.image_keys:
            n, size = len(self.image_keys), self.image_size
            frames = np.full((n, size, size, 3), 128, dtype=np.uint8)
        for _ in range(calls):
            self.plan(np.zeros(self.state_dim, np.float32), instruction, images=frames)
        self._generator.set_state(g)

    def check_images(self, images: Any, batch: int | None) -> list[torch.Tensor]:
        """A pixel policy's frames as the call's last input: ``[V, H, W, 3]`` uint8 (one
        observation; ``batch`` None) or ``[B, V, H, W, 3]``; ``[]`` for a state policy.

        Raises:
            ValueError: frames missing (or given to a state policy), not uint8, or of another
                view count or size than the policy was trained on.
        """
        a = check_images(images, self.image_keys, self.image_size, batch)
        if a is None:
            return []
        t = torch.from_numpy(a)
        return [t[None] if batch is None else t]

    @torch.inference_mode()
    def plan(
        self,
        state: npt.ArrayLike,
        instruction: str,
        noise: torch.Tensor | None = None,
        images: npt.ArrayLike | None = None,
    ) -> Plan:
        """One policy call: ``state`` ``[S]`` (robot units) and an instruction -> :class:`Plan`.

        ``noise`` ``[1, K, D]`` (or ``[K, D]``): the sampler's ``z_1`` (fresh from the seeded
        generator when None). ``images``: a pixel policy's camera frames ``[V, H, W, 3]``
        uint8 (views in :attr:`image_keys` order, as the camera gives them).

        Raises:
            ValueError: before the network call, a state that is not ``[S]`` finite real
                numbers within :data:`~elasticflow.modeling.states.MAX_STATE_ABS` (the message
                names the entry and its value), noise of another shape or with NaN/inf, an
                empty instruction, or frames that do not fit (:meth:`check_images`).
        """
        s = check_states(state, self.state_dim)
        frames = self.check_images(images, None)
        tokens, mask = self.embed(instruction)
        k, d = self.num_knots, self.action_dim
        if noise is None:
            z = self.noise()
        else:
            shape = (k, d) if getattr(noise, "ndim", 3) == 2 else (1, k, d)
            z = check_noise(noise, shape).reshape(1, k, d)
        if self.threads is not None and torch.get_num_threads() != self.threads:
            torch.set_num_threads(self.threads)
        fn = self._unguided_fn if self.guidance_scale == 1.0 else self._guided_fn
        knots, horizon = fn(
            torch.from_numpy(s)[None], tokens, mask, z, self._horizon_in, self._w, *frames
        )
        return Plan(knots[0].numpy().astype(np.float32, copy=False), float(horizon[0]))

    @torch.inference_mode()
    def plan_batch(
        self,
        states: npt.ArrayLike,
        instructions: list[str],
        noise: torch.Tensor,
        horizon_s: float | None = None,
        images: npt.ArrayLike | None = None,
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float64]]:
        """Batched call (tests, benchmarks): ``states`` ``[B, S]``, ``noise`` ``[B, K, D]``
        (and a pixel policy's ``images`` ``[B, V, H, W, 3]`` uint8) -> ``(knots [B, K, D],
        horizon_s [B])``; instructions are padded to one length.

        Raises:
            ValueError: before the network call, states, noise, instructions or a horizon
                that do not fit (as :meth:`plan`; one instruction per state, ``horizon_s``
                within the model's range).
        """
        s = torch.from_numpy(check_states(states, self.state_dim, batch=True, name="states"))
        b = s.shape[0]
        if isinstance(instructions, str) or len(instructions) != b:
            got = "a single str" if isinstance(instructions, str) else len(instructions)
            raise ValueError(f"instructions: one per state needed ({b}), got {got}")
        noise = check_noise(noise, (b, self.num_knots, self.action_dim))
        frames = self.check_images(images, b)
        if horizon_s is not None and not (
            isinstance(horizon_s, int | float) and self.t_min_s <= horizon_s <= self.t_max_s
        ):
            raise ValueError(
                f"horizon: {horizon_s!r} s is outside the model's range"
                f" [{self.t_min_s}, {self.t_max_s}] s"
            )
        embs = [self.embed(t) for t in instructions]
        length = max(t.shape[1] for t, _ in embs)
        dim = embs[0][0].shape[2]
        tokens = torch.zeros(len(embs), length, dim)
        mask = torch.zeros(len(embs), length, dtype=torch.bool)
        for i, (t, m) in enumerate(embs):
            tokens[i, : t.shape[1]] = t[0]
            mask[i, : m.shape[1]] = m[0]
        h = self.horizon_s if horizon_s is None else horizon_s
        hin = torch.full((s.shape[0],), -1.0 if h is None else float(h))
        fn = self._unguided_fn if self.guidance_scale == 1.0 else self._guided_fn
        knots, horizon = fn(s, tokens, mask, noise, hin, self._w, *frames)
        return knots.numpy().astype(np.float32), horizon.double().numpy()

    @property
    def horizon_label(self) -> float | str:
        """The horizon the plans cover, for reports: the fixed ``horizon_s`` (s) when one was
        given; ``"auto"`` for a model whose horizon head chooses it per call (trained on the
        elastic labels); otherwise the middle of the model's range (s), which a model without
        a trained head always runs at."""
        if self.horizon_s is not None:
            return self.horizon_s
        if self.metadata.get("elastic_horizon", True):
            return "auto"
        return 0.5 * (self.t_min_s + self.t_max_s)

    def __repr__(self) -> str:
        return (
            f"ExportedPolicy({str(self.path)!r}, {self.kind}, w={self.guidance_scale},"
            f" horizon={self.horizon_label})"
        )
