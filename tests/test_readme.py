"""The documentation holds: every command it prints parses, every driver is listed, and each
Python snippet of the README runs as printed without replacing a file of the user's.

**Commands.** They are read from the README, ``docs/*.md``, ``benches/README.md`` and
``experiments/README.md``: shell code blocks, untagged blocks and inline code that start with
``elasticflow``, ``python experiments/...`` or ``python benches/...`` (``.venv/bin/``
optional). None of them is run here (most take minutes to hours): each is parsed by its own
command's argparse parser, which is stopped right after parsing, so a flag the command no
longer has, a value its type refuses or a missing required argument fails the test, naming the
file and the command. Usage notation is read as such: ``[--flag VALUE]`` groups are optional
parts, each parsed too; ``A|B`` are alternatives; capitalised words are placeholders, filled
with a value the option takes. A command in the prose or in an untagged block may be a part of
one (``elasticflow eval --suite libero``): its command and each of its flags must exist. The
experiment drivers without argparse are checked on their subcommand words.

**Snippets.** Every README Python snippet runs twice in a fresh folder: once empty, where it
must run to its end, and once with a file of the user's at every file name it mentions
(``run.mcap``), where it must leave those files byte for byte as they were (refusing with one
``ValueError`` naming the file is the documented way, design.md section 12).
"""

from __future__ import annotations

import argparse
import ast
import re
import runpy
import shlex
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "benches" / "README.md", ROOT / "experiments" / "README.md",
        *sorted((ROOT / "docs").glob("*.md"))]  # fmt: skip
_START = re.compile(r"^(?:\.venv/bin/)?(?:elasticflow\s|python\s+(?:experiments|benches)/\S+\.py)")
#: Words of usage notation that stand for a value the reader fills in.
_PLACEHOLDER = re.compile(r"^<[^>]+>$|^[A-Z][A-Z0-9_]*(?:[.,/:=][A-Z0-9_.,]*)*$")
#: Values for placeholders of options whose type takes no plain number.
_VALUES = {"--latency": "none", "--horizon": "0.5"}


def _documented() -> list[tuple[str, str, bool]]:
    """(file, command, whole) for every documented command (module docstring); ``whole``: it
    stands in a shell code block, as a command to run, not in the prose or an untagged block
    of output (where it is often a part of one, ``elasticflow eval --suite libero``)."""
    out: list[tuple[str, str, bool]] = []
    for doc in DOCS:
        text = doc.read_text()
        found = []
        for lang, block in re.findall(r"```([a-z]*)\n(.*?)```", text, re.S):
            if lang == "python":
                continue
            block = re.sub(r"\\\n\s*", " ", block)  # a shell block's commands run as written;
            whole = lang in ("bash", "sh", "console")  # an untagged block is output or a sketch
            found += [(line.split(" #")[0].strip(), whole) for line in block.splitlines()]
        prose = re.sub(r"```.*?```", "", text, flags=re.S)
        found += [(s.strip(), False) for s in re.findall(r"`([^`\n]+)`", prose)]
        for cmd, whole in found:
            for part in re.split(r"\s*(?:&&|;)\s*", cmd):
                part = part.strip()
                if _START.match(part) and "..." not in part:
                    out.append((str(doc.relative_to(ROOT)), part, whole))
    return out


def _words(cmd: str) -> list[str]:
    words = shlex.split(cmd.replace("$(", "(").replace("`", ""))
    if words[0].startswith(".venv/bin/"):
        words[0] = words[0].removeprefix(".venv/bin/")
    return words


def _alternatives(words: list[str]) -> list[list[str]]:
    """The command with every ``[...]`` optional group out, and with each one in; ``A | B``
    written as one word pair picks ``A`` (each alternative is documented elsewhere too)."""
    text = " ".join(words)
    groups = re.findall(r"\[(-[^\[\]]*(?:\[[^\[\]]*\][^\[\]]*)*)\]", text)
    bare = re.sub(r"\[-[^\[\]]*(?:\[[^\[\]]*\][^\[\]]*)*\]", " ", text)
    out = [bare.split()]
    for g in groups:
        out.append([*bare.split(), *g.split()])
    return [[w.split("|")[0] if "|" in w and not w.startswith("-") else w for w in ws]
            for ws in out]  # fmt: skip


def _fill(words: list[str], parser: argparse.ArgumentParser | None) -> list[str]:
    """Placeholders replaced by a value the option takes: its first choice, a number where
    its type converts one, a word otherwise."""
    actions = parser._option_string_actions if parser is not None else {}
    out = []
    for i, w in enumerate(words):
        if i > 0 and _PLACEHOLDER.match(w):
            opt = words[i - 1]
            action = actions.get(opt)
            if opt in _VALUES:
                w = _VALUES[opt]
            elif action is not None and action.choices:
                w = str(next(iter(action.choices)))
            elif action is not None and action.type is not None:
                w = "1"
            else:
                w = "x"
        out.append(w)
    return out


class _Parsed(Exception):
    pass


#: The parser each call of :func:`_run` reached, and whether to stop before parsing.
_SEEN: dict[str, Any] = {}


@pytest.fixture
def parse_only(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every argparse parser stops right after parsing (or, to find the parser of a command,
    before it): nothing runs."""
    real = argparse.ArgumentParser.parse_args

    def parse(self: argparse.ArgumentParser, args: Any = None, namespace: Any = None) -> Any:
        _SEEN["parser"] = self
        if _SEEN.get("stop_before"):
            raise _Parsed
        real(self, args, namespace)
        raise _Parsed

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse)


def _run(words: list[str], stop_before: bool = False) -> str | None:
    """Runs ``words`` up to its argparse parse: None if it parses; otherwise what its parser
    said. The parser reached is left in ``_SEEN["parser"]``."""
    import contextlib
    import io

    _SEEN.clear()
    _SEEN["stop_before"] = stop_before
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            if words[0] == "elasticflow":
                from elasticflow.cli import main

                code = main(words[1:])
                return f"ran to exit {code} without reaching a parser"
            script = ROOT / words[1]
            if not script.is_file():
                return f"{words[1]}: no such driver"
            argv = sys.argv
            sys.argv = [str(script), *words[2:]]
            try:
                runpy.run_path(str(script), run_name="__main__")
            finally:
                sys.argv = argv
            return "the driver ran without parsing its arguments"
    except _Parsed:
        return None
    except SystemExit as e:
        return None if e.code in (0, None) else f"exit {e.code}: {err.getvalue().strip()[-300:]}"


def _leaf(parser: argparse.ArgumentParser | None, words: list[str]) -> Any:
    """The (sub)parser whose options ``words`` give: a subcommand word descends into its
    subparser (``metaworld_summary.py run --only``)."""
    while parser is not None:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        word = next((w for w in words if subs and w in subs[0].choices), None)
        if word is None:
            return parser
        parser = subs[0].choices[word]
        words = words[words.index(word) + 1 :]
    return parser


def _argparse_driver(path: Path) -> bool:
    return "argparse" in path.read_text()


def _manual_words(path: Path) -> set[str]:
    """The subcommand words a driver without argparse accepts: the string constants it
    compares ``argv`` with."""
    tree = ast.parse(path.read_text())
    return {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant)
            and isinstance(n.value, str) and n.value.isidentifier()}  # fmt: skip


COMMANDS = _documented()


def test_the_documentation_holds_commands() -> None:
    assert len(COMMANDS) > 100  # the extraction works (186 on 2026-12-25)
    assert any(c.startswith("elasticflow run --model default") for _, c, _ in COMMANDS)


@pytest.mark.usefixtures("parse_only")
@pytest.mark.parametrize(
    ("doc", "cmd", "whole"), COMMANDS, ids=[f"{d}:{c[:70]}" for d, c, _ in COMMANDS]
)
def test_a_documented_command_parses(doc: str, cmd: str, whole: bool) -> None:
    """A command of a code block parses whole; one in the prose may be a part of a command
    (``elasticflow eval --suite libero``): its command must exist and each of its flags."""
    from elasticflow.cli import COMMANDS as SUBCOMMANDS

    words = _words(cmd)
    if words[0] == "python" and not _argparse_driver(ROOT / words[1]):
        known = _manual_words(ROOT / words[1])
        sub = [w for w in words[2:3] if not w.startswith("-")]
        assert all(w in known for w in sub), f"{doc}: `{cmd}`: {sub} is not a subcommand"
        return
    if words[0] == "elasticflow" and not whole:
        names = words[1].split("/") if len(words) > 1 else []  # "eval/run": both
        if not names or not all(n in SUBCOMMANDS for n in names):
            return  # the program's name in prose ("`elasticflow` ..."), not a command
        variants = [[words[0], n, *words[2:]] for n in names]
    else:
        variants = [words]
    for variant in variants:
        for alt in _alternatives(variant):
            _run(alt, stop_before=True)
            parser = _leaf(_SEEN.get("parser"), alt)
            assert parser is not None, f"{doc}: `{cmd}`: reached no argument parser"
            filled = _fill(alt, parser)
            if whole:
                why = _run(filled)
                assert why is None, f"{doc}: `{cmd}` (as {' '.join(filled)}): {why}"
            else:
                flags = [w.split("=")[0] for w in filled if w.startswith("--")]
                unknown = [f for f in flags if f not in parser._option_string_actions]
                assert not unknown, f"{doc}: `{cmd}`: no such option {unknown}"


@pytest.mark.parametrize("folder", ["experiments", "benches"])
def test_every_driver_is_in_its_folders_readme(folder: str) -> None:
    readme = (ROOT / folder / "README.md").read_text()
    scripts = sorted(p.name for p in (ROOT / folder).iterdir() if p.suffix in (".py", ".rs"))
    missing = [s for s in scripts if f"`{s}`" not in readme]
    assert not missing, f"{folder}/README.md does not list {missing}"


# ---------------------------------------------------------------------------------------------
# The README's Python snippets
# ---------------------------------------------------------------------------------------------
SNIPPETS = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)


def _file_names(code: str) -> list[str]:
    """The file names a snippet writes or reads: string literals that look like ``name.ext``."""
    return sorted(set(re.findall(r"""["']([\w.-]+\.[a-z0-9]{2,5})["']""", code)))


def test_the_readme_has_its_snippets() -> None:
    assert len(SNIPPETS) >= 2
    assert any("RealtimeRunner" in s for s in SNIPPETS)


@pytest.mark.mujoco
@pytest.mark.realtime
@pytest.mark.parametrize("index", range(len(SNIPPETS)))
def test_a_readme_snippet_runs_and_keeps_the_users_files(
    index: int, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    code = SNIPPETS[index]
    empty = tmp_path / "empty"
    empty.mkdir()
    monkeypatch.chdir(empty)
    exec(compile(code, f"README.md snippet {index + 1}", "exec"), {"__name__": "__main__"})
    names = _file_names(code)
    for name in names:  # what the snippet writes, it wrote
        if name.endswith(".mcap"):
            assert (empty / name).stat().st_size > 0
    if not names:
        return
    crowded = tmp_path / "crowded"
    crowded.mkdir()
    monkeypatch.chdir(crowded)
    for name in names:
        (crowded / name).write_text(f"the user's own {name}")
    try:
        exec(compile(code, f"README.md snippet {index + 1}", "exec"), {"__name__": "__main__"})
    except ValueError as e:  # refused: one line that names the file
        assert "\n" not in str(e) and any(name in str(e) for name in names), e
    for name in names:
        assert (crowded / name).read_text() == f"the user's own {name}"
