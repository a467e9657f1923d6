"""The output helpers (``elasticflow.outputs``): strict JSON reports, and outputs never
written over devices, directories or the command's own inputs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from elasticflow.checks import InputError
from elasticflow.outputs import check_output, json_text, write_output


def test_reports_are_strict_json() -> None:
    text = json_text({"a": float("nan"), "b": [np.float32(np.inf), 1.5], "c": np.int64(3)})
    assert json.loads(text) == {"a": None, "b": [None, 1.5], "c": 3}


def test_write_output_follows_links_and_refuses_devices(tmp_path: Path) -> None:
    target = tmp_path / "t.json"
    target.write_text("old")
    link = tmp_path / "l.json"
    link.symlink_to(target)
    write_output(link, "new")
    assert link.is_symlink() and target.read_text() == "new"
    with pytest.raises(InputError, match="not a regular file"):
        write_output("/dev/null", "x")
    with pytest.raises(InputError, match="directory"):
        write_output(tmp_path, "x")
    with pytest.raises(InputError, match="also this command's input"):
        check_output("--out", link, inputs=[target])


def test_an_input_folder_of_links_holds_their_targets(tmp_path: Path) -> None:
    """The packaged default policy is a folder of links into ``models/``: an output path that
    is one of their targets is refused like a file inside the folder."""
    real = tmp_path / "real"
    real.mkdir()
    (real / "config.json").write_text("{}")
    links = tmp_path / "links"
    links.mkdir()
    (links / "config.json").symlink_to(real / "config.json")
    with pytest.raises(InputError, match="inside this command's input"):
        check_output("--json", real / "config.json", inputs=[links])
    assert check_output("--json", tmp_path / "other.json", inputs=[links])
