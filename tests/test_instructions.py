"""Tests for the Meta-World MT50 instruction phrasings."""

from __future__ import annotations

import pytest

from elasticflow.benchmark.instructions import PARAPHRASE, SPLITS, TRAIN, canonical, instructions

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
