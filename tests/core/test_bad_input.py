"""Bad input to the Rust core never aborts or segfaults the interpreter.

Crash cases run in a subprocess and assert a clean ``ValueError``; data-loss cases assert that
what was logged before the bad call is all still there. (The commands' cases are in
``tests/{deploy,training,benchmark}/test_bad_input.py``.)
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from elasticflow import _core

# ---------------------------------------------------------------------------------------------
# The Rust core: no input may abort or segfault the interpreter
# ---------------------------------------------------------------------------------------------
CRASH_CASES = {
    "horizon_labels 10**12 knots": """
        _core.horizon_labels(np.random.rand(50, 4), 0.0125, 10**12, np.array([.2, .5, 1.]), .01)
    """,
    "horizon_labels 2**64-1 knots": """
        _core.horizon_labels(np.random.rand(50, 4), 0.0125, 2**64 - 1, np.array([.2]), .01)
    """,
    "self-referencing dict": """
        d = {}; d["s"] = d
        _core.McapLogger(path).log("/a", 1, d)
    """,
    "dict nested 20,000 deep": """
        d = x = {}
        for _ in range(20_000):
            x["k"] = {}; x = x["k"]
        _core.McapLogger(path).log("/a", 1, d)
    """,
    "list nested 20,000 deep in a dict": """
        d = {"l": []}; x = d["l"]
        for _ in range(20_000):
            x.append([]); x = x[0]
        _core.McapLogger(path).log("/a", 1, d)
    """,
    "scheduler blend longer than its buffer": """
        _core.ActionScheduler(4, 8, 80.0, 10**12)
    """,
    "log on a device": """
        _core.McapLogger("/dev/null")
    """,
}


@pytest.mark.parametrize("case", list(CRASH_CASES))
def test_core_raises_instead_of_crashing(case: str, tmp_path: Path) -> None:
    body = textwrap.indent(textwrap.dedent(CRASH_CASES[case]).strip(), "    ")
    code = "\n".join([
        "import numpy as np",
        "from elasticflow import _core",
        f"path = {str(tmp_path / 'x.mcap')!r}",
        "try:",
        body,
        "except ValueError as e:",
        "    print('ValueError:', e)",
    ])  # fmt: skip
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, (case, r.returncode, r.stderr[-2000:])
    assert r.stdout.startswith("ValueError:"), (case, r.stdout, r.stderr[-2000:])


def test_deep_payload_error_names_the_topic_and_loses_nothing(tmp_path: Path) -> None:
    from elasticflow.deploy.logger import read_log

    path = tmp_path / "deep.mcap"
    log = _core.McapLogger(path)
    log.log("/ok", 1, {"v": 1})
    d: dict = {}
    d["s"] = d
    with pytest.raises(ValueError, match=r'nested more than 64 levels.*topic "/bad"'):
        log.log("/bad", 2, d)
    log.log("/ok", 3, {"v": 2})
    log.close()
    assert [m.data["v"] for m in read_log(path).messages] == [1, 2]
