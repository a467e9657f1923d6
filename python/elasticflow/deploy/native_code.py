"""Which AOTInductor packages may run their native library in this process.

An ``aoti`` export (:mod:`elasticflow.deploy.export`) carries a compiled shared library, and
loading it runs its code. Files from others are data, never code: so
:class:`~elasticflow.deploy.exported.ExportedPolicy` runs a package's library only when

- the package is the one shipped inside this installed package (``elasticflow/models/``: it
  came with the wheel, as trusted as the wheel's own code), or
- the library's SHA-256 is in this machine's trust list, where ``elasticflow export`` records
  every library it compiles (so a user's own exports run natively on the machine that made
  them), or
- the caller says so (``ExportedPolicy(..., trust_native=True)``, ``elasticflow run
  --trust-native``).

Any other package runs the TorchScript export it carries (the same call, slower), with a
warning saying how to trust it. The trust list is a text file of hex digests, one per line
(``#`` comments), at ``$ELASTICFLOW_TRUSTED_NATIVE`` or
``${XDG_CONFIG_HOME:-~/.config}/elasticflow/trusted-native-libraries.txt``.
"""

from __future__ import annotations

import hashlib
import os
import re
import warnings
import zipfile
from pathlib import Path

from elasticflow.shipped import MODELS_DIR

__all__ = ["TRUST_ENV", "library_digest", "record_trusted", "trust_file", "trusted_because"]

#: Environment variable naming the trust list's file (tests point it at a temporary file).
TRUST_ENV = "ELASTICFLOW_TRUSTED_NATIVE"
#: Largest trust list read (bytes); the rest is ignored.
MAX_TRUST_FILE = 1 << 20
_DIGEST = re.compile(r"^[0-9a-f]{64}$")


def trust_file() -> Path:
    """The trust list's path (it may not exist yet)."""
    env = os.environ.get(TRUST_ENV)
    if env:
        return Path(env)
    base = os.environ.get("XDG_CONFIG_HOME") or os.path.join(os.path.expanduser("~"), ".config")
    return Path(base) / "elasticflow" / "trusted-native-libraries.txt"


def library_digest(package: str | Path) -> str:
    """SHA-256 (hex) over the native libraries (``*.so``, ``*.dll``, ``*.dylib`` members, in
    name order) of an AOTInductor package.

    Raises:
        ValueError: the package holds no native library.
        OSError, zipfile.BadZipFile: unreadable package.
    """
    h = hashlib.sha256()
    with zipfile.ZipFile(package) as z:
        libs = sorted(n for n in z.namelist() if n.endswith((".so", ".dll", ".dylib")))
        if not libs:
            raise ValueError(f"{package}: no native library inside")
        for name in libs:
            h.update(name.rsplit("/", 1)[-1].encode())
            with z.open(name) as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
    return h.hexdigest()


def _trusted_digests() -> set[str]:
    path = trust_file()
    try:
        with open(path, "rb") as f:
            text = f.read(MAX_TRUST_FILE).decode("utf-8", errors="replace")
    except OSError:
        return set()
    return {w for line in text.splitlines() if _DIGEST.match(w := line.strip().split(" ")[0])}


def record_trusted(package: str | Path) -> None:
    """Adds ``package``'s library digest to the trust list (``elasticflow export`` calls it for
    every package it compiles). A list that cannot be written is a warning, not an error: the
    export stands, and runs natively with ``trust_native=True``."""
    path = trust_file()
    try:
        digest = library_digest(package)
        if digest in _trusted_digests():
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a", encoding="utf-8") as f:
            f.write(f"{digest} {Path(package).resolve()}\n")
    except (OSError, ValueError, zipfile.BadZipFile) as e:
        warnings.warn(
            f"export: could not record {package}'s native library as trusted in {path} ({e});"
            " load it with trust_native=True to run it natively",
            RuntimeWarning,
            stacklevel=2,
        )


def trusted_because(package: str | Path, trust_native: bool) -> str | None:
    """Why ``package``'s native library may run here (``"shipped"``, ``"made here"``,
    ``"asked for"``), or None when it may not."""
    if trust_native:
        return "asked for"
    real = Path(os.path.realpath(package))
    shipped = MODELS_DIR.iterdir() if MODELS_DIR.is_dir() else iter(())
    if any(real == Path(os.path.realpath(p)) for p in shipped):  # (links in a checkout)
        return "shipped"
    try:
        digest = library_digest(real)
    except (OSError, ValueError, zipfile.BadZipFile):
        return None
    return "made here" if digest in _trusted_digests() else None
