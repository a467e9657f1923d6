"""The MLP backbone (``model.backbone: mlp``): the DiT's interface, JVP-safe, exportable."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from elasticflow.config import ModelConfig, config_from_dict
from elasticflow.modeling.mlp import MLPPolicy

B, K, D, S, L, LANG = 5, 8, 3, 6, 4, 16


def make(**kw: object) -> MLPPolicy:
    torch.manual_seed(0)
    cfg = ModelConfig(
        backbone="mlp",
        action_dim=D,
        state_dim=S,
        num_knots=K,
        hidden=32,
        depth=2,
        **kw,  # type: ignore[arg-type]
    )
    model = MLPPolicy(cfg, lang_dim=LANG)
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():  # the zero-initialised FiLM / output layers get random weights
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.05)
    return model


def inputs(dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(1)
    state = torch.randn(B, S, generator=g, dtype=dtype)
    lang = torch.randn(B, L, LANG, generator=g, dtype=dtype)
    mask = torch.ones(B, L, dtype=torch.bool)
    mask[0, 2:] = False
    z = torch.randn(B, K, D, generator=g, dtype=dtype)
    t = torch.rand(B, generator=g, dtype=dtype) * 0.8 + 0.1
    r = t * torch.rand(B, generator=g, dtype=dtype)
    return state, lang, mask, z, r, t, torch.full((B,), 0.5, dtype=dtype)


def test_output_is_shaped_like_the_chunk_and_starts_at_zero() -> None:
    cfg = ModelConfig(backbone="mlp", action_dim=D, state_dim=S, num_knots=K, hidden=32, depth=2)
    fresh = MLPPolicy(cfg, lang_dim=LANG)
    state, lang, mask, z, r, t, h = inputs()
    out = fresh(z, r, t, h, fresh.encode_context(state, lang, mask))
    assert out.shape == (B, K, D)
    assert torch.count_nonzero(out) == 0  # zero-initialised output layer (AdaLN-Zero style)


def test_inputs_that_must_matter_do() -> None:
    model = make()
    state, lang, mask, z, r, t, h = inputs()
    ctx = model.encode_context(state, lang, mask)
    base = model(z, r, t, h, ctx)

    def differs(out: torch.Tensor) -> bool:
        return bool((out - base).abs().max() > 1e-5)

    assert differs(model(z + 0.5, r, t, h, ctx))
    assert differs(model(z, r * 0.5, t, h, ctx))  # t - r is an input
    assert differs(model(z, r, t * 0.9, h, ctx))
    assert differs(model(z, r, t, h * 2, ctx))
    assert differs(model(z, r, t, h, model.encode_context(state + 1, lang, mask)))
    lang2 = lang.clone()
    lang2[:, 0] += 1.0  # token 0 is the pooled sentence embedding the MLP reads
    assert differs(model(z, r, t, h, model.encode_context(state, lang2, mask)))
    drop = torch.ones(B, dtype=torch.bool)
    assert differs(model(z, r, t, h, model.encode_context(state, lang, mask, drop_language=drop)))


def test_horizon_input_can_be_switched_off_and_the_head_stays_in_range() -> None:
    model = make(horizon_input=False)
    state, lang, mask, z, r, t, h = inputs()
    ctx = model.encode_context(state, lang, mask)
    torch.testing.assert_close(model(z, r, t, h, ctx), model(z, r, t, h * 2, ctx))
    pred = model.predict_horizon(model.encode_context(state * 100, lang, mask))
    assert torch.all((pred >= 0.2) & (pred <= 1.0))


def test_guidance_scale_is_an_input_when_configured() -> None:
    model = make(guidance_input=True)
    state, lang, mask, z, r, t, h = inputs()
    ctx = model.encode_context(state, lang, mask)
    one = model(z, r, t, h, ctx, guidance_scale=torch.ones(B))
    torch.testing.assert_close(model(z, r, t, h, ctx), one)  # default w = 1
    assert (model(z, r, t, h, ctx, guidance_scale=torch.full((B,), 3.0)) - one).abs().max() > 1e-5


def test_jvp_equals_central_finite_difference() -> None:
    model = make().double()
    state, lang, mask, z, r, t, h = inputs(torch.float64)
    ctx = model.encode_context(state, lang, mask)
    v = torch.randn(B, K, D, dtype=torch.float64, generator=torch.Generator().manual_seed(9))

    def u(z_: torch.Tensor, r_: torch.Tensor, t_: torch.Tensor) -> torch.Tensor:
        return model(z_, r_, t_, h, ctx)

    _, dudt = torch.func.jvp(u, (z, r, t), (v, torch.zeros_like(r), torch.ones_like(t)))
    eps = 1e-5
    fd = (u(z + eps * v, r, t + eps) - u(z - eps * v, r, t - eps)) / (2 * eps)
    assert dudt.abs().max() > 1e-3
    torch.testing.assert_close(dudt, fd, rtol=1e-5, atol=1e-6)  # central FD, eps 1e-5


def test_backbone_is_a_checked_config_choice() -> None:
    with pytest.raises(ValueError, match=r"model\.backbone"):
        config_from_dict({"model": {"backbone": "resnet"}})
    with pytest.raises(ValueError, match="guidance_input"):
        config_from_dict({"objective": {"kind": "imf"}})
    with pytest.raises(ValueError, match="prediction"):
        config_from_dict({"objective": {"kind": "regression", "prediction": "x"}})


@pytest.mark.parametrize("backbone", ["mlp", "dit"])
@pytest.mark.parametrize(("kind", "prediction"), [("meanflow", "x"), ("imf", "x"), ("cfm", "x")])
def test_train_and_export_each_backbone(
    tmp_path: Path, demo_file: Path, backbone: str, kind: str, prediction: str
) -> None:
    """A few real training steps, then the TorchScript export gives the eager actions."""
    from elasticflow.deploy.export import export_model
    from elasticflow.deploy.exported import ExportedPolicy
    from elasticflow.modeling.inference import ChunkPolicy
    from elasticflow.training.train import train

    cfg = config_from_dict(
        {
            "model": {"backbone": backbone, "action_dim": 3, "state_dim": 5, "num_knots": 6,
                      "hidden": 32, "depth": 1, "heads": 2, "fourier_freqs": 8,
                      "t_min": 0.2, "t_max": 0.4, "language_encoder": "hash:32",
                      "guidance_input": kind == "imf"},
            "objective": {"kind": kind, "prediction": prediction},
            "train": {"data": [str(demo_file)], "steps": 5, "batch_size": 8, "log_every": 1,
                      "ckpt_every": 5, "lr": 3e-3, "warmup_steps": 1, "threads": 1,
                      "out_dir": str(tmp_path / "run")},
        }
    )  # fmt: skip
    res = train(cfg, progress=False)
    assert res.checkpoint is not None
    # raw weights: after 5 steps the EMA is still almost the (zero-output) initialisation
    out = export_model(
        res.checkpoint, tmp_path / "m.pt", "torchscript", guidance_scale=2.0, weights="raw"
    )
    eager = ChunkPolicy(res.checkpoint, guidance_scale=2.0, weights="raw")
    exp = ExportedPolicy(out, guidance_scale=2.0)
    rng = np.random.default_rng(0)
    states = rng.normal(size=(2, 5)).astype(np.float32)
    noise = torch.randn(2, 6, 3, generator=torch.Generator().manual_seed(0))
    texts = ["open the drawer", "press the button"]
    a = eager(states, texts, noise=noise)
    knots, horizon = exp.plan_batch(states, texts, noise)
    np.testing.assert_allclose(knots, a.knots, atol=1e-5, rtol=0)
    np.testing.assert_allclose(horizon, a.horizon_s, atol=1e-6, rtol=0)
    unguided = ChunkPolicy(res.checkpoint, guidance_scale=1.0, weights="raw")(
        states, texts, noise=noise
    )
    assert np.abs(unguided.knots - a.knots).max() > 1e-6  # the scale reaches the network


class _Tokens(torch.nn.Module):
    """A stand-in image encoder: each image's pixels as ``n`` tokens of ``dim``."""

    def __init__(self, n: int, dim: int = 3) -> None:
        super().__init__()
        self.num_tokens, self.dim, self.name = n, dim, "tokens"

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.float().flatten(1)[:, : self.num_tokens * self.dim]
        return x.reshape(images.shape[0], self.num_tokens, self.dim)


def test_image_tokens_flattened_when_few_pooled_when_many() -> None:
    """Where a token is in the image is information for a CNN grid (flattened, so a swap of two
    tokens changes the context); hundreds of patch tokens are averaged (a swap does not)."""
    torch.manual_seed(0)
    cfg = ModelConfig(backbone="mlp", action_dim=D, state_dim=S, num_knots=K, hidden=32, depth=2)
    state, lang = torch.randn(2, S), torch.randn(2, 1, LANG)
    mask = torch.ones(2, 1, dtype=torch.bool)
    for n, flat in ((4, True), (20, False)):
        model = MLPPolicy(cfg, LANG, _Tokens(n))  # type: ignore[arg-type]
        assert model.flat_image is flat
        images = torch.rand(2, 1, 3, 8, 8)
        swapped = images.clone().flatten(2)
        swapped[..., :3], swapped[..., 3:6] = (
            images.flatten(2)[..., 3:6],
            images.flatten(2)[..., :3],
        )
        a = model.encode_context(state, lang, mask, images).pooled
        b = model.encode_context(state, lang, mask, swapped.reshape(images.shape)).pooled
        assert (not torch.allclose(a, b)) is flat
    with pytest.raises(ValueError, match="built with a vision encoder"):
        model.encode_context(state, lang, mask)
