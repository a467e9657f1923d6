"""Natural-language instructions for the 50 Meta-World v3 tasks (MT50).

The phrasings below were written for this project; they are not taken from Meta-World or from any
other benchmark.  Each task has two disjoint sets of phrasings:

``train``
    Four phrasings per task.  These are the only instructions used to build demonstrations, so
    they are the only words the policy ever sees during training.
``paraphrase``
    Two phrasings per task that never appear in training data.  They say the same thing with
    clearly different wording (other verbs, nouns and sentence structure) and are used to test
    whether the policy generalises to unseen language.

The policy receives no task id: tasks are told apart only by these words.  Every phrasing must
therefore identify its task uniquely, including its variant (a wall obstacle, pressing top-down,
acting from the side, moving something backwards toward the robot, and so on).  Phrasings for a
task without a variant deliberately carry the contrasting cue where one exists (for example
"from the front" for ``button-press-v3`` and "forward" for ``plate-slide-v3``).

All phrasings are imperative, start in lower case and carry no trailing period.

The phrasings live in ``instructions.json`` next to this module (shipped in the wheel): one entry
per task, in sorted task order, each with a ``train`` and a ``paraphrase`` list.  The file is read
and checked once, on import; a malformed file raises ``ValueError`` naming the task and field.
"""

from __future__ import annotations

import json
from importlib import resources
from typing import Any

__all__ = ["PARAPHRASE", "SPLITS", "TRAIN", "canonical", "instructions"]

SPLITS: tuple[str, ...] = ("train", "paraphrase")

_DATA_FILE = "instructions.json"


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """``json`` object hook: a repeated key (task or field) is an error, not a silent override."""
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"{_DATA_FILE}: duplicate key {key!r}")
        out[key] = value
    return out


def _phrasings(task: str, split: str, value: object) -> tuple[str, ...]:
    """Check one field of one task: a non-empty list of non-empty, distinct strings."""
    where = f"{_DATA_FILE}: task {task!r}, field {split!r}"
    if not isinstance(value, list) or not value:
        raise ValueError(f"{where}: expected a non-empty list of strings, got {value!r}")
    for phrase in value:
        if not isinstance(phrase, str) or not phrase.strip():
            raise ValueError(f"{where}: expected a non-empty string, got {phrase!r}")
    if len(set(value)) != len(value):
        raise ValueError(f"{where}: a phrasing is repeated")
    return tuple(value)


def _parse(text: str) -> dict[str, dict[str, tuple[str, ...]]]:
    """Parse and validate the table: ``{split: {task: phrasings}}``, tasks in file order.

    Every task must carry exactly the fields of :data:`SPLITS`, and no phrasing may appear twice
    anywhere (the words are the only thing telling tasks, and seen from unseen wording, apart).
    """
    raw = json.loads(text, object_pairs_hook=_no_duplicate_keys)
    if not isinstance(raw, dict) or not raw:
        raise ValueError(f"{_DATA_FILE}: expected a non-empty object of tasks")
    tables: dict[str, dict[str, tuple[str, ...]]] = {split: {} for split in SPLITS}
    seen: dict[str, tuple[str, str]] = {}
    for task, fields in raw.items():
        if not isinstance(fields, dict) or set(fields) != set(SPLITS):
            got = sorted(fields) if isinstance(fields, dict) else fields
            raise ValueError(
                f"{_DATA_FILE}: task {task!r}: expected fields {list(SPLITS)}, got {got!r}"
            )
        for split in SPLITS:
            phrases = _phrasings(task, split, fields[split])
            for phrase in phrases:
                if phrase in seen:
                    other_task, other_split = seen[phrase]
                    raise ValueError(
                        f"{_DATA_FILE}: task {task!r}, field {split!r}: {phrase!r} already "
                        f"appears in task {other_task!r}, field {other_split!r}"
                    )
                seen[phrase] = (task, split)
            tables[split][task] = phrases
    return tables


_BY_SPLIT: dict[str, dict[str, tuple[str, ...]]] = _parse(
    resources.files(__package__ or "elasticflow.benchmark")
    .joinpath(_DATA_FILE)
    .read_text(encoding="utf-8")
)
TRAIN: dict[str, tuple[str, ...]] = _BY_SPLIT["train"]
PARAPHRASE: dict[str, tuple[str, ...]] = _BY_SPLIT["paraphrase"]


def instructions(task: str, split: str = "train") -> tuple[str, ...]:
    """Return the phrasings of ``task`` (a Meta-World v3 name such as ``"reach-v3"``) in ``split``.

    Raises ``ValueError`` naming the offending argument when the task or split is unknown.
    """
    if split not in _BY_SPLIT:
        raise ValueError(f"split: unknown instruction split {split!r}; valid: {', '.join(SPLITS)}")
    table = _BY_SPLIT[split]
    if task not in table:
        raise ValueError(
            f"task: unknown Meta-World task {task!r}; valid: {', '.join(sorted(table))}"
        )
    return table[task]


def canonical(task: str) -> str:
    """Return the canonical (first ``train``) phrasing of ``task``."""
    return instructions(task, "train")[0]
