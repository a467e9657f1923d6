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


def test_write_output_on_a_full_disk_names_the_file_and_leaves_nothing(full_disk):
    from elasticflow.outputs import OutputError, write_output

    target = full_disk / "report.json"
    with pytest.raises(OutputError, match=r"--json: cannot write .*report.json: no space left"):
        write_output(target, b"0" * 3_000_000, "--json")
    assert list(full_disk.iterdir()) == []


def test_free_space_check_refuses_a_write_that_cannot_fit(full_disk):
    from elasticflow.outputs import OutputError, check_free_space

    check_free_space("--out", full_disk / "small.bin", 1000)
    with pytest.raises(OutputError, match=r"no space left on device \(needs about 5\.0 MB"):
        check_free_space("--out", full_disk / "big.bin", 5_000_000)


def test_marker_marks_only_real_folders(tmp_path):
    from elasticflow.outputs import MARKER_FILE, owned_kind, write_marker

    run = tmp_path / "run"
    run.mkdir()
    assert owned_kind(run) is None
    write_marker(run, "run")
    assert owned_kind(run) == "run"
    link = tmp_path / "link"
    link.symlink_to(run)
    assert owned_kind(link) is None  # a link is never this project's folder
    (run / MARKER_FILE).write_text("[1, 2]")
    assert owned_kind(run) is None


def test_interrupted_command_exits_130_with_one_line(capsys, monkeypatch):
    import elasticflow.cli as cli

    def interrupted(argv):
        raise KeyboardInterrupt

    import sys
    import types

    monkeypatch.setitem(cli.COMMANDS, "nap", ("tests_interrupt_module", "test"))
    mod = types.ModuleType("tests_interrupt_module")
    mod.main = interrupted  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "tests_interrupt_module", mod)
    assert cli.main(["nap"]) == 130
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "interrupted" in err and "Traceback" not in err


def test_an_existing_file_is_replaced_only_with_overwrite_and_only_if_ours(tmp_path):
    from elasticflow.outputs import report_text

    ours = tmp_path / "eval.json"
    ours.write_text(report_text({"mean_success": 0.9}, "eval"))
    theirs = tmp_path / "notes.json"
    theirs.write_text('{"mean_success": 0.9}')
    with pytest.raises(InputError, match=r"--json: .*eval.json exists; pass --overwrite"):
        check_output("--json", ours)
    assert check_output("--json", ours, overwrite=True) == ours
    with pytest.raises(InputError, match="not an ElasticFlow output"):
        check_output("--json", theirs, overwrite=True)
    assert json.loads(ours.read_text())["written_by"] == "elasticflow eval"


def test_signatures_of_every_format_this_project_writes(tmp_path):
    import h5py
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from elasticflow._core import McapLogger
    from elasticflow.outputs import WRITTEN_BY, written_by_elasticflow

    png, other_png = tmp_path / "a.png", tmp_path / "b.png"
    fig = plt.figure()
    fig.savefig(png, metadata={"Software": WRITTEN_BY})
    fig.savefig(other_png)
    plt.close(fig)
    h5, other_h5 = tmp_path / "a.hdf5", tmp_path / "b.hdf5"
    with h5py.File(h5, "w") as f:
        f.attrs["written_by"] = "elasticflow data metaworld"
    with h5py.File(other_h5, "w") as f:
        f.attrs["written_by"] = "robomimic"
    log = tmp_path / "a.mcap"
    logger = McapLogger(str(log))
    logger.close()
    garbage = tmp_path / "c.bin"
    garbage.write_bytes(b"\x00" * 100)
    assert [written_by_elasticflow(p) for p in (png, h5, log)] == [True, True, True]
    assert [written_by_elasticflow(p) for p in (other_png, other_h5, garbage)] == [False] * 3


def test_result_json_is_compact_and_exact() -> None:
    """Lists without objects on one line, objects indented; the values are unchanged."""
    import json

    from elasticflow.outputs import json_text

    d = {"tasks": {"a": {"success": [True, False] * 50, "paths": [{"xy": [[0.1, 0.2]] * 30}]}},
         "nan": float("nan"), "empty": {}, "none": []}  # fmt: skip
    text = json_text(d)
    assert json.loads(text) == {**d, "nan": None}
    assert len(text.splitlines()) < 20  # not one line per list entry
    assert '"success": [true, false, true' in text


def test_plots_are_small_and_signed(tmp_path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from elasticflow.outputs import png_bytes, written_by_elasticflow

    fig, ax = plt.subplots()
    ax.bar(range(10), range(10))
    data = png_bytes(fig)
    plt.close(fig)
    (tmp_path / "p.png").write_bytes(data)
    assert data.startswith(b"\x89PNG") and written_by_elasticflow(tmp_path / "p.png")


def test_docs_stay_small() -> None:
    """docs/ at most 15 MB in the tree (issue 37); each result keeps a bounded sample of hand
    paths (evaluate.PATHS_KEPT per task)."""
    import json

    from elasticflow.benchmark.evaluate import PATHS_KEPT

    docs = Path(__file__).resolve().parents[1] / "docs"
    size = sum(p.stat().st_size for p in docs.rglob("*") if p.is_file())
    assert size <= 15e6, f"docs/ is {size / 1e6:.1f} MB"
    for f in docs.rglob("*.json"):
        d = json.loads(f.read_text())
        tasks = d.get("tasks") if isinstance(d, dict) else None
        if not isinstance(tasks, dict):
            continue
        kept = [len(v.get("paths", [])) for v in tasks.values() if isinstance(v, dict)]
        assert max(kept, default=0) <= PATHS_KEPT, f
