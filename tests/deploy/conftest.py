"""Fixtures of the deploy tests: copies of the shipped export with edited metadata."""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from elasticflow.deploy.exported import DEFAULT_EXPORTED_MODEL, TORCHSCRIPT_FALLBACK

EditMetadata = Callable[[Callable[[dict[str, Any]], None]], Path]


@pytest.fixture
def export_with_metadata(tmp_path: Path) -> EditMetadata:
    """``make(edit)``: a copy of the shipped TorchScript export (:func:`shipped_torchscript`)
    whose ``elasticflow.json`` ``edit`` changed in place (the graph and weights are the shipped
    file's), in ``tmp_path``."""

    def make(edit: Callable[[dict[str, Any]], None]) -> Path:
        return _rewrite(tmp_path / "edited.pt", edit)

    return make


def shipped_torchscript() -> bytes:
    """The shipped export's TorchScript file: the TorchScript export the shipped AOTInductor
    package carries as its fallback (both entry points, the same metadata)."""
    with zipfile.ZipFile(DEFAULT_EXPORTED_MODEL) as z:
        inner = [n for n in z.namelist() if n.endswith("/" + TORCHSCRIPT_FALLBACK)]
        if not inner:  # the shipped file is itself TorchScript
            return DEFAULT_EXPORTED_MODEL.read_bytes()
        return z.read(inner[0])


@pytest.fixture
def shipped_torchscript_file(tmp_path: Path) -> Path:
    """The shipped export's TorchScript file (:func:`shipped_torchscript`), in ``tmp_path``."""
    path = tmp_path / "shipped.pt"
    path.write_bytes(shipped_torchscript())
    return path


def _rewrite(dst: Path, edit: Callable[[dict[str, Any]], None]) -> Path:
    with zipfile.ZipFile(io.BytesIO(shipped_torchscript())) as zin, \
            zipfile.ZipFile(dst, "w") as zout:  # fmt: skip
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename.endswith("/extra/elasticflow.json"):
                meta = json.loads(data)
                meta.update(export_format="torchscript", guided_entry=True)
                edit(meta)
                data = json.dumps(meta).encode()
            zout.writestr(item, data)
    return dst
