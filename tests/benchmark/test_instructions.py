"""Tests for the Meta-World MT50 instruction phrasings."""

from __future__ import annotations

import json
from importlib import resources
from typing import Any

import pytest

from elasticflow.benchmark import instructions as instructions_module
from elasticflow.benchmark.instructions import PARAPHRASE, SPLITS, TRAIN, canonical, instructions
from elasticflow.benchmark.metaworld import MT50

STOPWORDS = frozenset(
    "a an the to of on in into from and with it its then so that by at up down out off".split()
)


def _content_words(phrase: str) -> set[str]:
    return {w for w in phrase.lower().split() if w not in STOPWORDS}


def _jaccard(a: set[str], b: set[str]) -> float:
    union = a | b
    return len(a & b) / len(union) if union else 1.0


def test_fifty_tasks_in_both_splits() -> None:
    assert len(TRAIN) == 50
    assert set(TRAIN) == set(PARAPHRASE)
    assert SPLITS == ("train", "paraphrase")


def test_phrasing_counts() -> None:
    for task in TRAIN:
        assert len(TRAIN[task]) == 4, task
        assert len(PARAPHRASE[task]) == 2, task


def test_all_phrasings_distinct() -> None:
    everything = [p for table in (TRAIN, PARAPHRASE) for ps in table.values() for p in ps]
    assert len(everything) == len(set(everything))
    train_all = {p for ps in TRAIN.values() for p in ps}
    for task, ps in PARAPHRASE.items():
        for p in ps:
            assert p not in train_all, (task, p)


def test_paraphrases_reworded() -> None:
    for task, ps in PARAPHRASE.items():
        for p in ps:
            for t in TRAIN[task]:
                score = _jaccard(_content_words(p), _content_words(t))
                assert score <= 0.6, (task, p, t, score)


def test_accessors() -> None:
    for task in TRAIN:
        assert instructions(task) == TRAIN[task]
        assert instructions(task, "paraphrase") == PARAPHRASE[task]
        assert canonical(task) == TRAIN[task][0]


def test_unknown_task() -> None:
    with pytest.raises(ValueError, match=r"^task:.*'foo'.*reach-v3"):
        instructions("foo")
    with pytest.raises(ValueError, match=r"^task:"):
        canonical("foo")


def test_unknown_split() -> None:
    with pytest.raises(ValueError, match=r"^split:.*'test'.*paraphrase"):
        instructions("reach-v3", "test")


def _data_text() -> str:
    return resources.files("elasticflow.benchmark").joinpath("instructions.json").read_text("utf-8")


def test_loaded_table_invariants() -> None:
    assert tuple(TRAIN) == MT50  # every MT50 task, in sorted order
    assert list(PARAPHRASE) == list(TRAIN)
    for task in TRAIN:
        assert all(type(t) is tuple for t in (TRAIN[task], PARAPHRASE[task])), task
        assert canonical(task) in TRAIN[task], task
        assert not set(TRAIN[task]) & set(PARAPHRASE[task]), task
        for p in TRAIN[task] + PARAPHRASE[task]:
            assert p == p.strip() and p[0].islower() and not p.endswith("."), (task, p)


def test_data_file_is_canonical_json() -> None:
    """The shipped file is pretty-printed with one entry per task, splits in SPLITS order."""
    text = _data_text()
    data = json.loads(text)
    assert list(data) == sorted(data)
    assert all(list(fields) == list(SPLITS) for fields in data.values())
    assert text == json.dumps(data, indent=2, ensure_ascii=False) + "\n"
    assert data == {t: {"train": list(TRAIN[t]), "paraphrase": list(PARAPHRASE[t])} for t in TRAIN}


def _malformed(mutate: Any) -> str:
    data = json.loads(_data_text())
    mutate(data)
    return json.dumps(data)


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda d: d["reach-v3"].pop("paraphrase"), r"task 'reach-v3': expected fields"),
        (lambda d: d["reach-v3"].update(extra=["x"]), r"task 'reach-v3': expected fields"),
        (lambda d: d["reach-v3"].update(train=[]), r"task 'reach-v3', field 'train'"),
        (lambda d: d["reach-v3"].update(train="reach"), r"task 'reach-v3', field 'train'"),
        (lambda d: d["push-v3"]["paraphrase"].append(""), r"task 'push-v3', field 'paraphrase'"),
        (lambda d: d["push-v3"]["paraphrase"].append(3), r"task 'push-v3', field 'paraphrase'"),
        (
            lambda d: d["push-v3"]["train"].append(d["push-v3"]["train"][0]),
            r"task 'push-v3', field 'train': a phrasing is repeated",
        ),
        (
            lambda d: d["sweep-v3"]["paraphrase"].append(d["sweep-v3"]["train"][1]),
            r"task 'sweep-v3', field 'paraphrase'.*task 'sweep-v3', field 'train'",
        ),
        (
            lambda d: d["sweep-v3"]["train"].append(d["reach-v3"]["train"][0]),
            r"task 'sweep-v3', field 'train'.*task 'reach-v3', field 'train'",
        ),
    ],
)
def test_malformed_file_names_task_and_field(mutate: Any, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        instructions_module._parse(_malformed(mutate))


def test_malformed_file_structure() -> None:
    with pytest.raises(ValueError, match=r"non-empty object of tasks"):
        instructions_module._parse("[]")
    with pytest.raises(ValueError, match=r"duplicate key 'reach-v3'"):
        instructions_module._parse('{"reach-v3": {}, "reach-v3": {}}')
    good = _data_text()
    assert instructions_module._parse(good) == {"train": TRAIN, "paraphrase": PARAPHRASE}
