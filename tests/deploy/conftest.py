"""Fixtures of the deploy tests: copies of the shipped export with edited metadata."""

from __future__ import annotations

import json
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from elasticflow.deploy.exported import DEFAULT_EXPORTED_MODEL

EditMetadata = Callable[[Callable[[dict[str, Any]], None]], Path]


@pytest.fixture
def export_with_metadata(tmp_path: Path) -> EditMetadata:
    """``make(edit)``: a copy of the shipped TorchScript export whose ``elasticflow.json``
    ``edit`` changed in place (the graph and weights are the shipped file's), in ``tmp_path``."""

    def make(edit: Callable[[dict[str, Any]], None]) -> Path:
        return _rewrite(tmp_path / "edited.pt", edit)

    return make


def _rewrite(dst: Path, edit: Callable[[dict[str, Any]], None]) -> Path:
    with zipfile.ZipFile(DEFAULT_EXPORTED_MODEL) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename.endswith("/extra/elasticflow.json"):
                meta = json.loads(data)
                edit(meta)
                data = json.dumps(meta).encode()
            zout.writestr(item, data)
    return dst
