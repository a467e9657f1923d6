"""States, noise and instructions from outside, on the real exported policy and the real eager
policy: every bad state is a ``ValueError`` naming the entry before the network runs, noise of
another shape names the expected one, and the instruction cache stays bounded."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from elasticflow.deploy.exported import ExportedPolicy
from elasticflow.modeling.inference import ChunkPolicy
from elasticflow.modeling.states import MAX_STATE_ABS, check_noise, check_states

TEXT = "open the drawer"
K, D, S = 16, 4, 39


def _with(index: int, value: Any, dtype: Any = np.float64) -> np.ndarray:
    s = np.zeros(S, dtype=dtype)
    s[index] = value
    return s


#: (state, what the message must say): each way a state can be unusable
BAD_STATES = [
    (_with(5, np.nan), r"state\[5\] is nan"),
    (_with(0, np.inf), r"state\[0\] is inf"),
    (_with(38, -np.inf), r"state\[38\] is -inf"),
    (_with(7, 1e30), r"state\[7\] is 1e\+30"),
    (_with(7, 1e39), r"state\[7\] is 1e\+39"),  # inf once in float32
    (_with(2, 2 * MAX_STATE_ABS), r"state\[2\] is 2000000\.0.*<= 1e\+06"),
    (_with(3, np.nan, np.float32), r"state\[3\] is nan"),
    (
        _with(4, 1 + 2j, np.complex128),
        r"real numbers, got dtype complex128 \(\(1\+2j\) at state\[4\]",
    ),
    (np.zeros(S, np.complex64), "real numbers, got dtype complex64"),
    (np.array([0.0] * 10 + [None] + [0.0] * 28, dtype=object), r"None at state\[10\]"),
    (np.array([0.0] * 10 + ["x"] + [0.0] * 28, dtype=object), r"'x' at state\[10\]"),
    (np.ones(S, dtype=bool), "real numbers, got dtype bool"),
    (["0.1"] * S, "real numbers, got dtype <U3"),
    (np.zeros(7), "expected 39 values, got 7"),
    (np.zeros(0), "expected 39 values, got 0"),
    (np.zeros((1, S)), r"expected shape \[39\], got \[1, 39\]"),
    (np.zeros((S, 1)), r"expected shape \[39\], got \[39, 1\]"),
    (np.float64(0.0), r"expected shape \[39\], got \[\]"),
    ([[0.0] * S, [0.0]], "not an array of numbers"),  # ragged
]


@pytest.fixture(scope="module")
def exported() -> ExportedPolicy:
    return ExportedPolicy("default", threads=1)


@pytest.fixture(scope="module")
def eager() -> ChunkPolicy:
    return ChunkPolicy("default")


@pytest.mark.parametrize(("state", "message"), BAD_STATES)
def test_a_bad_state_is_refused_before_the_call(
    exported: ExportedPolicy, eager: ChunkPolicy, state: Any, message: str
) -> None:
    calls = []
    fn = exported._unguided_fn if exported.guidance_scale == 1.0 else exported._guided_fn

    def counting(*args: Any) -> Any:
        calls.append(1)
        return fn(*args)

    exported._unguided_fn = exported._guided_fn = counting
    try:
        with pytest.raises(ValueError, match=message):
            exported.plan(state, TEXT)
    finally:
        exported._unguided_fn = exported._guided_fn = fn
    assert calls == []  # the network never ran
    with pytest.raises(ValueError, match=message.replace("state", "states")):
        check_states(state, S, name="states")
    if getattr(state, "shape", None) != (1, S):  # [1, S]: a batch of one for the eager policy
        with pytest.raises(ValueError, match="states"):
            eager(state, [TEXT])


def test_a_bad_row_of_a_batch_is_named_by_row_and_entry(
    exported: ExportedPolicy, eager: ChunkPolicy
) -> None:
    states = np.zeros((3, S))
    states[2, 9] = np.nan
    noise = torch.zeros(3, K, D)
    with pytest.raises(ValueError, match=r"states\[2, 9\] is nan"):
        exported.plan_batch(states, [TEXT] * 3, noise)
    with pytest.raises(ValueError, match=r"states\[2, 9\] is nan"):
        eager(states, [TEXT] * 3)
    with pytest.raises(ValueError, match=r"states: expected shape \[B, 39\], got \[3, 1, 39\]"):
        eager(states[:, None], [TEXT] * 3)
    with pytest.raises(ValueError, match=r"instructions: one per state needed \(3\), got 2"):
        exported.plan_batch(np.zeros((3, S)), [TEXT] * 2, noise)
    with pytest.raises(ValueError, match="not a str"):
        eager(np.zeros((1, S)), TEXT)
    with pytest.raises(ValueError, match=r"horizon: 5\.0 s is outside"):
        exported.plan_batch(np.zeros((3, S)), [TEXT] * 3, noise, horizon_s=5.0)


@pytest.mark.parametrize(
    ("noise", "message"),
    [
        (torch.zeros(1, K, D + 1), r"noise: expected shape \[1, 16, 4\], got \[1, 16, 5\]"),
        (torch.zeros(2, K, D), r"expected shape \[1, 16, 4\], got \[2, 16, 4\]"),
        (torch.zeros(K * D), r"expected shape \[1, 16, 4\], got \[64\]"),
        (torch.zeros(K, D + 1), r"expected shape \[16, 4\], got \[16, 5\]"),
        (torch.zeros(1, K, D, dtype=torch.int64), "expected a float tensor"),
        (torch.zeros(1, K, D, dtype=torch.complex64), "expected a float tensor"),
        (torch.full((1, K, D), float("nan")), r"noise\[0, 0, 0\] is nan"),
        ("noise", "expected a float tensor"),
    ],
)
def test_noise_of_another_shape_names_the_expected_one(
    exported: ExportedPolicy, noise: Any, message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        exported.plan(np.zeros(S), TEXT, noise=noise)


def test_batched_noise_is_checked_against_the_batch(
    exported: ExportedPolicy, eager: ChunkPolicy
) -> None:
    states = np.zeros((2, S))
    for bad in (torch.zeros(3, K, D), torch.zeros(2, K + 1, D), torch.zeros(K, D)):
        want = r"expected shape \[2, 16, 4\]"
        with pytest.raises(ValueError, match=want):
            exported.plan_batch(states, [TEXT] * 2, bad)
        with pytest.raises(ValueError, match=want):
            eager(states, [TEXT] * 2, noise=bad)
    inf = torch.zeros(2, K, D)
    inf[1, 3, 2] = float("inf")
    with pytest.raises(ValueError, match=r"noise\[1, 3, 2\] is inf"):
        eager(states, [TEXT] * 2, noise=inf)


def test_good_inputs_still_plan_and_agree(exported: ExportedPolicy, eager: ChunkPolicy) -> None:
    """Lists, float64, int arrays and [K, D] noise are all accepted; the exported and the eager
    policy agree on them as before."""
    noise = torch.randn(2, K, D, generator=torch.Generator().manual_seed(0))
    states = np.random.default_rng(0).normal(size=(2, S)) * 0.1
    knots, _ = exported.plan_batch(states.tolist(), [TEXT] * 2, noise)
    ref = eager(states, [TEXT] * 2, noise=noise)
    if exported.guidance_scale == eager.guidance_scale:
        np.testing.assert_allclose(knots, ref.knots, atol=1e-4)
    one = exported.plan(states[1], TEXT, noise=noise[1])
    np.testing.assert_allclose(one.knots, knots[1], atol=1e-5)
    assert np.all(np.isfinite(exported.plan(np.zeros(S, np.int64), TEXT).knots))
    assert check_states([MAX_STATE_ABS] * S, S).dtype == np.float32
    assert check_noise(np.zeros((1, K, D)), (1, K, D)).dtype == torch.float32


def test_the_check_costs_microseconds(exported: ExportedPolicy) -> None:
    """The check is a small part of a call (about 0.7 ms on a free core): under 10 %."""
    s = np.random.default_rng(1).normal(size=S).astype(np.float32)
    exported.warmup(TEXT)
    n = 2000
    t0 = time.perf_counter()
    for _ in range(n):
        check_states(s, S)
    check_us = (time.perf_counter() - t0) / n * 1e6
    t0 = time.perf_counter()
    for _ in range(50):
        exported.plan(s, TEXT)
    call_us = (time.perf_counter() - t0) / 50 * 1e6
    assert check_us < 50 and check_us < 0.1 * call_us, (check_us, call_us)


def test_the_instruction_cache_is_a_bounded_lru(export_with_metadata: Any) -> None:
    """5,000 distinct instructions keep at most ``cache_size`` embeddings (they grew without
    bound before: 289 MB); a repeated instruction is a hit, the least recently used goes first,
    and the counts are in describe()."""
    path: Path = export_with_metadata(lambda m: m.update(language_encoder="hash:384"))
    p = ExportedPolicy(path, cache_size=64)
    for i in range(5000):
        p.embed(f"instruction number {i}")
    info = p.cache_info()
    assert info == {"size": 64, "maxsize": 64, "hits": 0, "misses": 5000}
    kept = sum(t.numel() * t.element_size() for t, _ in p._cache.values())
    assert kept < 64 * 64 * 384 * 4  # 64 entries of at most 64 tokens
    first = p.embed("instruction number 4999")  # the newest: kept
    assert p.cache_info()["hits"] == 1
    p.embed("instruction number 4936")  # the oldest still kept: now the most recent
    p.embed("a new one")  # evicts the least recently used (4937), not 4936
    assert "instruction number 4936" in p._cache and "instruction number 4937" not in p._cache
    assert p.cache_info()["hits"] == 2 and p.embed("instruction number 4999") is first
    s = np.zeros(S, np.float32)
    for _ in range(3):
        p.plan(s, "press the button")
    d = p.describe()["instruction_cache"]
    assert d["hits"] == 3 + 2 and d["misses"] == 5002 and d["size"] == 64
    # one cache, not two: the encoder this policy built keeps no embeddings of its own
    assert p._language is not None and p._language.cache_info()["size"] == 0
    with pytest.raises(ValueError, match="cache_size"):
        ExportedPolicy(path, cache_size=0)
