"""The DiT policy: shapes, conditioning, masking, vision tokens, horizon head, config errors."""

import pytest
import torch

from elasticflow.config import ModelConfig
from elasticflow.modeling.dit import DiTPolicy
from elasticflow.modeling.vision import SmallCNN

B, K, D, S = 4, 8, 3, 5


def make(vision: bool = False, **kw: object) -> DiTPolicy:
    torch.manual_seed(0)
    fields = dict(action_dim=D, state_dim=S, num_knots=K, hidden=32, depth=2, heads=4) | kw
    cfg = ModelConfig(**fields)  # type: ignore[arg-type]
    model = DiTPolicy(cfg, lang_dim=16, vision=SmallCNN(dim=24) if vision else None)
    with torch.no_grad():  # leave AdaLN-Zero's identity start so outputs depend on inputs
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return model


def inputs() -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(1)
    return (
        torch.randn(B, S, generator=g),
        torch.randn(B, 6, 16, generator=g),
        torch.ones(B, 6, dtype=torch.bool),
        torch.randn(B, K, D, generator=g),
    )


def test_output_is_shaped_like_the_chunk() -> None:
    model = make()
    state, lang, mask, z = inputs()
    ctx = model.encode_context(state, lang, mask)
    assert ctx.tokens.shape == (B, 1 + 6, 32) and ctx.mask.shape == (B, 7)
    u = model(z, torch.zeros(B), torch.ones(B), torch.full((B,), 0.5), ctx)
    assert u.shape == (B, K, D) and u.dtype == torch.float32


def test_padding_tokens_do_not_change_the_output() -> None:
    model = make()
    state, lang, mask, z = inputs()
    mask[:, 4:] = False
    args = (z, torch.zeros(B), torch.ones(B), torch.full((B,), 0.5))
    a = model(*args, model.encode_context(state, lang, mask))
    lang2 = lang.clone()
    lang2[:, 4:] = 100.0
    b = model(*args, model.encode_context(state, lang2, mask))
    torch.testing.assert_close(a, b)


def test_inputs_that_must_matter_do() -> None:
    model = make()
    state, lang, mask, z = inputs()
    ctx = model.encode_context(state, lang, mask)
    base = model(z, torch.zeros(B), torch.ones(B), torch.full((B,), 0.5), ctx)
    other_t = model(z, torch.zeros(B), torch.full((B,), 0.5), torch.full((B,), 0.5), ctx)
    other_h = model(z, torch.zeros(B), torch.ones(B), torch.full((B,), 0.9), ctx)
    null = model.encode_context(state, lang, mask, drop_language=torch.ones(B, dtype=torch.bool))
    other_l = model(z, torch.zeros(B), torch.ones(B), torch.full((B,), 0.5), null)
    for other in (other_t, other_h, other_l):
        assert (other - base).abs().max() > 1e-4
    # Without the horizon input (ablation), T has no effect.
    flat = make(horizon_input=False)
    ctx = flat.encode_context(state, lang, mask)
    a = flat(z, torch.zeros(B), torch.ones(B), torch.full((B,), 0.5), ctx)
    b = flat(z, torch.zeros(B), torch.ones(B), torch.full((B,), 0.9), ctx)
    torch.testing.assert_close(a, b)


def test_vision_tokens_are_trained_with_the_policy() -> None:
    model = make(vision=True)
    state, lang, mask, z = inputs()
    images = torch.randint(0, 255, (B, 2, 3, 32, 32), dtype=torch.uint8)
    ctx = model.encode_context(state, lang, mask, images)
    assert ctx.tokens.shape[1] == 1 + 2 * 16 + 6  # state + 2 views x 16 CNN tokens + language
    u = model(z, torch.zeros(B), torch.ones(B), torch.full((B,), 0.5), ctx)
    u.square().sum().backward()
    assert model.vision is not None
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.vision.parameters())
    with pytest.raises(ValueError, match="images"):
        model.encode_context(state, lang, mask)


def test_horizon_head_stays_in_range() -> None:
    model = make(t_min=0.2, t_max=1.5)
    state, lang, mask, _ = inputs()
    h = model.predict_horizon(model.encode_context(state, lang, mask))
    assert h.shape == (B,) and torch.all((h >= 0.2) & (h <= 1.5))


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"hidden": 30}, "model.hidden: 30 must be divisible by model.heads=4"),
        ({"num_knots": 1}, "model.num_knots"),
        ({"t_min": 2.0, "t_max": 1.0}, "model.t_min/t_max"),
        ({"dropout": 1.0}, "model.dropout"),
    ],
)
def test_bad_model_configs(kw: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        make(**kw)


def test_state_in_the_conditioning_vector() -> None:
    """``state_to_cond``: the state also enters the AdaLN vector (and the horizon head) through
    its own MLP; without it the network is the original one, parameter for parameter."""
    plain, fixed = make(), make(state_to_cond=True)
    extra = {n for n, _ in fixed.named_parameters()} - {n for n, _ in plain.named_parameters()}
    assert extra and all(n.startswith("state_cond.") for n in extra)
    state, lang, mask, z = inputs()
    r, t, h = torch.zeros(B), torch.ones(B), torch.full((B,), 0.5)
    ctx = fixed.encode_context(state, lang, mask)
    base = fixed(z, r, t, h, ctx)
    with torch.no_grad():
        fixed.state_cond[-1].bias.add_(1.0)  # only the conditioning path of the state changes
    ctx2 = fixed.encode_context(state, lang, mask)
    assert (fixed(z, r, t, h, ctx2) - base).abs().max() > 1e-4
    assert (fixed.predict_horizon(ctx2) - fixed.predict_horizon(ctx)).abs().max() > 1e-6
