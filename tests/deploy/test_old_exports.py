"""An exported file written before the guidance scale's rename and before operating points
(its metadata says ``cfg_scale`` and records no operating point) still loads and runs."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from elasticflow.config import OperatingPoint
from elasticflow.deploy.exported import ExportedPolicy


def _to_old(meta: dict) -> None:
    meta["cfg_scale"] = meta.pop("guidance_scale")
    meta.pop("operating_point")


def test_an_old_export_loads_with_its_guidance_scale(
    export_with_metadata: Callable[..., Path],
) -> None:
    old = ExportedPolicy(export_with_metadata(_to_old), seed=1)
    new = ExportedPolicy("default", seed=1)
    assert old.guidance_scale == new.guidance_scale == 1.0
    assert old.operating_point == OperatingPoint(1, 4, 1.0) == new.operating_point
    state = np.linspace(-0.2, 0.2, 39)
    a, b = old.plan(state, "open the drawer"), new.plan(state, "open the drawer")
    np.testing.assert_array_equal(a.knots, b.knots)
    assert a.horizon_s == b.horizon_s


def test_the_shipped_torchscript_acts_as_it_did_under_no_grad() -> None:
    """plan() runs under inference_mode since issue 21; the shipped TorchScript export (inside
    the shipped package) gives the actions its graph gave under no_grad (the call before), bit
    for bit."""
    import torch

    model = ExportedPolicy("default", seed=3, backend="torchscript")
    state = np.linspace(-0.3, 0.3, 39).astype(np.float32)
    noise = torch.randn(1, 16, 4, generator=torch.Generator().manual_seed(5))
    tokens, mask = model.embed("open the drawer")
    with torch.no_grad():
        knots, horizon = model._unguided_fn(
            torch.from_numpy(state)[None], tokens, mask, noise, model._horizon_in, model._w
        )
    p = model.plan(state, "open the drawer", noise)
    np.testing.assert_array_equal(p.knots, knots[0].numpy())
    assert p.horizon_s == float(horizon[0]) and model.backend == "torchscript (asked for)"
