"""MeanFlow identity, baselines, samplers and guidance (docs/design.md sections 2 and 3)."""

import math

import numpy as np
import pytest
import torch

import elasticflow
from elasticflow.config import ModelConfig, ObjectiveConfig
from elasticflow.modeling.base import Context
from elasticflow.modeling.dit import DiTPolicy
from elasticflow.modeling.objectives import (
    GuidanceContext,
    Objective,
    guided,
    meanflow_target,
    sample_flow_times,
)
from elasticflow.modeling.time_embedding import GaussianFourierFeatures

B, K, D, S, L, LANG = 6, 8, 3, 5, 4, 16


def tiny_policy(seed: int = 0, **kw: object) -> DiTPolicy:
    torch.manual_seed(seed)
    cfg = ModelConfig(action_dim=D, state_dim=S, num_knots=K, hidden=32, depth=2, heads=2, **kw)  # type: ignore[arg-type]
    return DiTPolicy(cfg, lang_dim=LANG)


def batch(seed: int = 1) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    state = torch.randn(B, S, generator=g)
    lang = torch.randn(B, L, LANG, generator=g)
    mask = torch.ones(B, L, dtype=torch.bool)
    mask[0, 2:] = False
    horizon = torch.full((B,), 0.5)
    return state, lang, mask, horizon


def randomise(model: torch.nn.Module) -> None:
    """Gives the zero-initialised AdaLN / output layers random weights, so derivatives are
    non-trivial."""
    g = torch.Generator().manual_seed(123)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.05)


def test_fourier_features_match_the_rust_kernel() -> None:
    ff = GaussianFourierFeatures(64, sigma=4.0, seed=3)
    x = torch.rand(50)
    rust = elasticflow.fourier_features(x.numpy(), ff.freqs.numpy())
    np.testing.assert_allclose(ff(x).numpy(), rust, atol=1e-6)


def test_jvp_equals_central_finite_difference() -> None:
    model = tiny_policy().double()
    randomise(model)
    state, lang, mask, horizon = (a.double() if a.is_floating_point() else a for a in batch())
    ctx = model.encode_context(state, lang, mask)
    g = torch.Generator().manual_seed(5)
    z = torch.randn(B, K, D, generator=g, dtype=torch.float64)
    v = torch.randn(B, K, D, generator=g, dtype=torch.float64)
    t = torch.rand(B, generator=g, dtype=torch.float64) * 0.8 + 0.1
    r = t * torch.rand(B, generator=g, dtype=torch.float64)

    def u(z_: torch.Tensor, r_: torch.Tensor, t_: torch.Tensor) -> torch.Tensor:
        return model(z_, r_, t_, horizon, ctx)

    _, dudt = torch.func.jvp(u, (z, r, t), (v, torch.zeros_like(r), torch.ones_like(t)))
    h = 1e-5
    fd = (u(z + h * v, r, t + h) - u(z - h * v, r, t - h)) / (2 * h)
    assert dudt.abs().max() > 1e-3  # a non-trivial derivative
    torch.testing.assert_close(dudt, fd, rtol=1e-5, atol=1e-7)


def test_target_from_the_true_average_velocity_is_itself() -> None:
    """Gaussian data x ~ N(mu, s^2 I): the flow is linear, so u(z, r, t) is known exactly:
    z_tau = m_tau + (sd_tau / sd_t) (z - m_t), m_tau = (1 - tau) mu,
    sd_tau = sqrt((1 - tau)^2 s^2 + tau^2), u = (z_t - z_r) / (t - r)."""
    torch.set_default_dtype(torch.float64)
    try:
        mu = torch.tensor([0.5, -1.0, 2.0]).reshape(1, 1, 3)
        s = 0.3

        def m(tau: torch.Tensor) -> torch.Tensor:
            return (1 - tau)[:, None, None] * mu

        def sd(tau: torch.Tensor) -> torch.Tensor:
            return torch.sqrt((1 - tau) ** 2 * s**2 + tau**2)[:, None, None]

        def u_true(z: torch.Tensor, r: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            z_r = m(r) + sd(r) / sd(t) * (z - m(t))
            return (z - z_r) / (t - r)[:, None, None]

        def v_true(z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            dsd = ((t - 1) * s**2 + t) / sd(t).squeeze() ** 2  # d/dt log sd
            return -mu + dsd[:, None, None] * (z - m(t))

        g = torch.Generator().manual_seed(0)
        t = torch.rand(64, generator=g) * 0.8 + 0.15
        r = t * torch.rand(64, generator=g) * 0.9
        z = m(t) + sd(t) * torch.randn(64, 2, 3, generator=g)
        u, u_tgt = meanflow_target(u_true, z, r, t, v_true(z, t))
        torch.testing.assert_close(u_tgt, u, rtol=1e-9, atol=1e-9)
        # And a wrong velocity field does not satisfy the identity.
        _, bad = meanflow_target(u_true, z, r, t, v_true(z, t) + 0.1)
        assert (bad - u).abs().max() > 1e-2
    finally:
        torch.set_default_dtype(torch.float32)


def test_flow_time_sampling() -> None:
    cfg = ObjectiveConfig(r_neq_t_fraction=0.25)
    r, t = sample_flow_times(20000, cfg, generator=torch.Generator().manual_seed(0))
    assert torch.all(r <= t) and torch.all((0 < r) & (t < 1))
    assert abs(float((r < t).float().mean()) - 0.25) < 0.02
    # logit-normal(-0.4, 1): the median of the larger draw is above sigmoid(-0.4)
    assert float(t.median()) > 1 / (1 + math.exp(0.4))


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["meanflow", "cfm", "diffusion", "regression"])
def test_loss_falls_on_a_tiny_problem(kind: str) -> None:
    model = tiny_policy(seed=2)
    obj = Objective(ObjectiveConfig(kind=kind, prediction="u", adaptive_p=0.0))  # type: ignore[arg-type]
    state, lang, mask, horizon = batch()
    g = torch.Generator().manual_seed(7)
    target = torch.sin(torch.linspace(0, 3, K))[None, :, None] * state[:, :D].unsqueeze(1) * 0.3
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(150):
        ctx = model.encode_context(state, lang, mask)
        loss, _ = obj.loss(model, target, horizon, ctx, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    first, last = np.mean(losses[:10]), np.mean(losses[-10:])
    assert last < 0.5 * first, (kind, first, last)


@pytest.mark.parametrize("kind", ["meanflow", "cfm", "diffusion", "regression"])
@pytest.mark.parametrize("nfe", [1, 4])
def test_sampler_shapes_and_dtypes(kind: str, nfe: int) -> None:
    model = tiny_policy()
    obj = Objective(ObjectiveConfig(kind=kind, prediction="u"))  # type: ignore[arg-type]
    state, lang, mask, horizon = batch()
    ctx = model.encode_context(state, lang, mask)
    null = model.encode_context(state, lang, mask, drop_language=torch.ones(B, dtype=torch.bool))
    out = obj.sample(model, horizon, ctx, null, nfe=nfe, shape=(B, K, D))
    assert out.shape == (B, K, D) and out.dtype == torch.float32
    assert torch.isfinite(out).all()


def test_meanflow_one_step_is_noise_minus_average_velocity() -> None:
    model = tiny_policy()
    randomise(model)
    obj = Objective(ObjectiveConfig(kind="meanflow", prediction="u"))
    state, lang, mask, horizon = batch()
    ctx = model.encode_context(state, lang, mask)
    z1 = torch.randn(B, K, D)
    x = obj.sample(model, horizon, ctx, nfe=1, noise=z1)
    zeros, ones = torch.zeros(B), torch.ones(B)
    torch.testing.assert_close(x, z1 - model(z1, zeros, ones, horizon, ctx))


def test_guidance_scale_one_is_the_conditional_output() -> None:
    model = tiny_policy()
    randomise(model)
    state, lang, mask, horizon = batch()
    ctx = model.encode_context(state, lang, mask)
    null = model.encode_context(state, lang, mask, drop_language=torch.ones(B, dtype=torch.bool))
    z, r, t = torch.randn(B, K, D), torch.zeros(B), torch.ones(B)
    cond = model(z, r, t, horizon, ctx)
    # w = 1 through the batched cond/null path equals the conditional output.
    both = Context.cat(ctx, null)
    out = model(z.repeat(2, 1, 1), r.repeat(2), t.repeat(2), horizon.repeat(2), both)
    c, n = out.chunk(2)
    torch.testing.assert_close(n + 1.0 * (c - n), cond, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(guided(model, horizon, ctx, null, 1.0)(z, r, t), cond)
    w2 = guided(model, horizon, ctx, null, 2.0)(z, r, t)
    torch.testing.assert_close(w2, 2 * c - n, rtol=1e-5, atol=1e-5)
    assert (w2 - cond).abs().max() > 1e-4  # the instruction matters after randomisation


def test_folded_guidance_with_unit_weight_is_plain_meanflow() -> None:
    model = tiny_policy()
    randomise(model)
    state, lang, mask, horizon = batch()
    x = torch.randn(B, K, D).clamp(-1, 1)
    drop = torch.zeros(B, dtype=torch.bool)
    drop[0] = True
    ctx = model.encode_context(state, lang, mask, drop_language=drop)
    gctx = GuidanceContext(
        cond=model.encode_context(state, lang, mask),
        null=model.encode_context(state, lang, mask, drop_language=torch.ones(B, dtype=torch.bool)),
        dropped=drop,
    )
    plain = Objective(ObjectiveConfig(kind="meanflow"))
    folded = Objective(ObjectiveConfig(kind="meanflow", guidance="folded", folded_w=1.0))
    l1, _ = plain.loss(model, x, horizon, ctx, generator=torch.Generator().manual_seed(3))
    l2, _ = folded.loss(model, x, horizon, ctx, gctx, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(l1, l2)
    strong = Objective(ObjectiveConfig(kind="meanflow", guidance="folded", folded_w=2.0))
    l3, _ = strong.loss(model, x, horizon, ctx, gctx, generator=torch.Generator().manual_seed(3))
    assert abs(float(l3.detach()) - float(l1.detach())) > 1e-6
    with pytest.raises(ValueError, match="GuidanceContext"):
        folded.loss(model, x, horizon, ctx)


# --------------------------------------------------------------------------------------------
# Output parameterisation, flow-time options, Improved MeanFlow (issue 10)
# --------------------------------------------------------------------------------------------
def test_x_prediction_one_step_returns_the_clean_estimate() -> None:
    """With ``prediction="x"`` one MeanFlow step is ``x_hat(z_1, 0, 1)`` itself, and k steps
    are the DDIM-like convex blends ``z_r = (r/t) z_t + (1 - r/t) x_hat``."""
    model = tiny_policy()
    randomise(model)
    obj = Objective(ObjectiveConfig(kind="meanflow", prediction="x"))
    state, lang, mask, horizon = batch()
    ctx = model.encode_context(state, lang, mask)
    z1 = torch.randn(B, K, D)
    zeros, ones = torch.zeros(B), torch.ones(B)
    x = obj.sample(model, horizon, ctx, nfe=1, noise=z1)
    torch.testing.assert_close(x, model(z1, zeros, ones, horizon, ctx))
    x2 = obj.sample(model, horizon, ctx, nfe=2, noise=z1)
    half = torch.full((B,), 0.5)
    z_half = 0.5 * z1 + 0.5 * model(z1, half, ones, horizon, ctx)
    torch.testing.assert_close(x2, model(z_half, zeros, half, horizon, ctx), rtol=1e-5, atol=1e-5)


def test_x_prediction_loss_is_the_velocity_error_in_data_units() -> None:
    """cfm with x-prediction regresses the clean chunk: its loss is ``||x_hat - x||^2``, which
    is ``t^2`` times the error of the implied velocity ``(z - x_hat) / t``."""
    model = tiny_policy()
    randomise(model)
    state, lang, mask, horizon = batch()
    ctx = model.encode_context(state, lang, mask)
    x = torch.randn(B, K, D).clamp(-1, 1)
    cfg = ObjectiveConfig(kind="cfm", prediction="x")
    loss, _ = Objective(cfg).loss(
        model, x, horizon, ctx, generator=torch.Generator().manual_seed(4)
    )
    g = torch.Generator().manual_seed(4)
    eps = torch.randn(x.shape, generator=g)  # the loss's own draw order
    _, t = sample_flow_times(B, cfg, generator=g)
    z = (1 - t)[:, None, None] * x + t[:, None, None] * eps
    x_hat = model(z, t, t, horizon, ctx)
    v_err = (((z - x_hat) / t[:, None, None] - (eps - x)) ** 2).flatten(1).sum(1)
    torch.testing.assert_close(loss, (v_err * t**2).mean(), rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(loss, ((x_hat - x) ** 2).flatten(1).sum(1).mean())


@pytest.mark.parametrize(
    ("opts", "check"),
    [
        ({"time_dist": "uniform", "gap_dist": "uniform", "r_neq_t_fraction": 0.0}, "uniform"),
        ({"gap_dist": "uniform", "r_neq_t_fraction": 1.0}, "gap"),
        ({"endpoint_fraction": 0.3}, "endpoint"),
    ],
)
def test_flow_time_options(opts: dict, check: str) -> None:
    cfg = ObjectiveConfig(**opts)
    r, t = sample_flow_times(40000, cfg, generator=torch.Generator().manual_seed(0))
    assert torch.all((0 <= r) & (r <= t) & (t <= 1))
    if check == "uniform":  # t uniform on [0, 1], every row r = t
        assert (
            abs(float(t.mean()) - 0.5) < 0.01 and abs(float((t < 0.1).float().mean()) - 0.1) < 0.01
        )
        assert torch.equal(r, t)
    elif check == "gap":  # (t - r) / t uniform on [0, 1]
        frac = (t - r) / t
        assert (
            abs(float(frac.mean()) - 0.5) < 0.01
            and abs(float((frac < 0.2).float().mean()) - 0.2) < 0.01
        )
    else:
        end = (r == 0) & (t == 1)
        assert abs(float(end.float().mean()) - 0.3) < 0.01


def test_imf_compound_velocity_of_the_true_field_is_the_marginal_velocity() -> None:
    """Improved MeanFlow's ``V = u + (t - r) sg(du/dt)``, with the tangent taken from the field's
    own ``u(z, t, t)``, is exactly the marginal velocity when ``u`` is the true average
    velocity (Gaussian data, where both are known in closed form); a wrong ``u`` is not."""
    from elasticflow.modeling.objectives import imf_compound_velocity

    torch.set_default_dtype(torch.float64)
    try:
        mu, s = torch.tensor([0.5, -1.0, 2.0]).reshape(1, 1, 3), 0.3

        def m(tau: torch.Tensor) -> torch.Tensor:
            return (1 - tau)[:, None, None] * mu

        def sd(tau: torch.Tensor) -> torch.Tensor:
            return torch.sqrt((1 - tau) ** 2 * s**2 + tau**2)[:, None, None]

        def v_true(z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            dsd = ((t - 1) * s**2 + t) / sd(t).squeeze() ** 2
            return -mu + dsd[:, None, None] * (z - m(t))

        def u_true(z: torch.Tensor, r: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            z_r = m(r) + sd(r) / sd(t) * (z - m(t))
            gap = (t - r)[:, None, None]
            return torch.where(gap > 0, (z - z_r) / gap.clamp(min=1e-12), v_true(z, t))

        g = torch.Generator().manual_seed(0)
        t = torch.rand(64, generator=g) * 0.8 + 0.15
        r = t * torch.rand(64, generator=g) * 0.9
        z = m(t) + sd(t) * torch.randn(64, 2, 3, generator=g)
        u, big_v = imf_compound_velocity(u_true, z, r, t)
        torch.testing.assert_close(u, u_true(z, r, t))
        torch.testing.assert_close(big_v, v_true(z, t), rtol=1e-7, atol=1e-7)

        def u_bad(z: torch.Tensor, r: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return u_true(z, r, t) * (1 + 0.2 * (t - r))[:, None, None]

        _, bad = imf_compound_velocity(u_bad, z, r, t)
        assert (bad - v_true(z, t)).abs().max() > 1e-2
    finally:
        torch.set_default_dtype(torch.float32)


def _guidance_input_policy() -> DiTPolicy:
    torch.manual_seed(0)
    # sigma 1, as in the shipped recipe: sigma 4's fast time features make the JVP blow up
    cfg = ModelConfig(action_dim=D, state_dim=S, num_knots=K, hidden=32, depth=2, heads=2,
                      guidance_input=True, fourier_sigma=1.0)  # fmt: skip
    return DiTPolicy(cfg, lang_dim=LANG)


@pytest.mark.slow
def test_imf_loss_falls_and_its_guidance_is_one_pass_at_any_scale() -> None:
    model = _guidance_input_policy()
    obj = Objective(ObjectiveConfig(kind="imf", prediction="x", adaptive_p=0.0))
    state, lang, mask, horizon = batch()
    g = torch.Generator().manual_seed(7)
    target = torch.sin(torch.linspace(0, 3, K))[None, :, None] * state[:, :D].unsqueeze(1) * 0.3
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    drop = torch.zeros(B, dtype=torch.bool)
    drop[0] = True
    for _ in range(150):
        ctx = model.encode_context(state, lang, mask, drop_language=drop)
        null = model.encode_context(state, lang, mask, drop_language=torch.ones_like(drop))
        loss, _ = obj.loss(model, target, horizon, ctx, GuidanceContext(ctx, null, drop), g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:10])
    with pytest.raises(ValueError, match="GuidanceContext"):
        obj.loss(model, target, horizon, model.encode_context(state, lang, mask))
    # Inference: one forward pass told w, no null rows.
    ctx = model.encode_context(state, lang, mask)
    calls: list[int] = []
    model.register_forward_hook(lambda mod, args, out: calls.append(args[0].shape[0]))
    z1 = torch.randn(B, K, D)
    a = obj.sample(model, horizon, ctx, None, nfe=1, guidance_scale=1.0, noise=z1)
    b = obj.sample(model, horizon, ctx, None, nfe=1, guidance_scale=3.0, noise=z1)
    assert calls == [B, B]  # batch B each: no doubled conditional/null batch
    assert (a - b).abs().max() > 1e-4
