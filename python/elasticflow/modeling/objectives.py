"""Training objectives and samplers; one network, selected by :class:`ObjectiveConfig.kind`.

Conventions (docs/design.md sections 2 and 3): ``t = 0`` is data, ``t = 1`` is noise,
``z_t = (1 - t) x + t eps``, ``v = eps - x``; the network is called as
``model(z, r, t, horizon_s, ctx)`` on chunks ``[B, K, D]``.

- ``meanflow``: the network is the average velocity ``u(z, r, t)``. Target
  ``u_tgt = sg(v - (t - r) du/dt)`` with ``du/dt`` the forward-mode JVP of ``u`` along
  ``(dz, dr, dt) = (v, 0, 1)`` (``torch.func.jvp``); per-sample squared error summed over the
  chunk, divided by ``sg((err + eps) ** p)``. ``(r, t)`` logit-normal, a fraction with ``r = t``.
  One step: ``x = z_1 - u(z_1, 0, 1)``; k steps walk a decreasing grid.
- ``cfm``: conditional flow matching, the network is the instantaneous velocity ``v(z, t)``
  (called with ``r = t``); Euler with k steps.
- ``diffusion``: DDPM epsilon prediction on a cosine schedule of ``diffusion_steps`` steps
  (network time ``(k + 1) / N``, ``r = t``); DDIM (deterministic) sampling with k steps.
- ``regression``: plain MSE regression of the chunk (the network sees zeros instead of noise).

Classifier-free guidance: at inference ``u_g = u(.|null) + w (u(.|instr) - u(.|null))`` as one
batched forward pass of conditional and null rows; or training-time ("folded") guidance, where
the MeanFlow target velocity becomes ``w' v + kappa u(z,t,t|c) + (1 - w' - kappa) u(z,t,t|null)``
so a single unguided call gives guided actions.

- ``imf``: Improved MeanFlow (Geng et al. 2025). The network is still the average velocity
  ``u(z, r, t | c, w)`` and takes the guidance scale ``w`` as an input (``model.guidance_input``).
  The loss is on the instantaneous velocity, re-parameterised through ``u``:
  ``V = u(z, r, t) + (t - r) sg(du/dt)``, ``du/dt`` the JVP along ``(dz, dr, dt) = (sg(u(z, t,
  t)), 0, 1)`` (the network's own marginal velocity as the tangent, not the sampled ``v``),
  regressed on the guided conditional velocity ``v_g = w (eps - x) + (1 - w) sg(u(z, t, t |
  null, 1))``, with ``w ~ U[1, imf_w_max]`` per row (``w = 1`` on null-instruction rows). One
  unguided call at inference gives guided actions at whatever ``w`` it is given.

Output parameterisation (``prediction``, docs/design.md section 2), for meanflow, imf and cfm: ``u``
(the network is the velocity) or ``x`` (the network is a clean-chunk estimate ``x_hat`` and
``u = (z - x_hat) / max(t, x_t_floor)``; the loss is the velocity error times ``t^2``, i.e.
measured in data units). Every sampler sees the velocity, so the identity and the samplers are
the same for both; with ``x``, one MeanFlow step returns ``x_hat(z_1, 0, 1)`` itself.
"""

from __future__ import annotations

import functools
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from elasticflow.config import ObjectiveConfig
from elasticflow.modeling.base import Context

VelocityFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
"""``(z [B, K, D], r [B], t [B]) -> [B, K, D]``: the network with its conditioning bound."""


@dataclass
class GuidanceContext:
    """What training-time (folded) guidance needs besides the training context: the same rows
    conditioned (``cond``) and unconditioned (``null``), and which rows were dropped."""

    cond: Context
    null: Context
    dropped: torch.Tensor  # [B] bool


def _bcast(s: torch.Tensor) -> torch.Tensor:
    return s[:, None, None]


def sample_flow_times(
    batch: int,
    cfg: ObjectiveConfig,
    device: torch.device | str = "cpu",
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(r, t)`` ``[B]`` each, ``0 <= r <= t <= 1`` (options in :class:`ObjectiveConfig`).

    ``t`` from ``time_dist``; ``r`` the smaller of two draws (``gap_dist="pair"``, ``t`` the
    larger) or ``t - r ~ U[0, t]`` (``"uniform"``); a fraction ``1 - r_neq_t_fraction`` of the
    rows gets ``r = t`` (the flow-matching case), and ``endpoint_fraction`` of the rows is set
    to ``(r, t) = (0, 1)``."""

    def draw(n: int) -> torch.Tensor:
        if cfg.time_dist == "uniform":
            return torch.rand(n, batch, generator=generator, device=device)
        g = torch.randn(n, batch, generator=generator, device=device)
        return torch.sigmoid(g * cfg.logit_normal_std + cfg.logit_normal_mean)

    if cfg.gap_dist == "pair":
        s = draw(2)
        t, r = s.max(dim=0).values, s.min(dim=0).values
    else:
        t = draw(1)[0]
        r = t * torch.rand(batch, generator=generator, device=device)
    keep = torch.rand(batch, generator=generator, device=device) < cfg.r_neq_t_fraction
    r = torch.where(keep, r, t)
    if cfg.endpoint_fraction > 0:
        end = torch.rand(batch, generator=generator, device=device) < cfg.endpoint_fraction
        r = torch.where(end, torch.zeros_like(r), r)
        t = torch.where(end, torch.ones_like(t), t)
    return r, t


def as_velocity(fn: VelocityFn, prediction: str, t_floor: float) -> VelocityFn:
    """The velocity field of a network output: ``fn`` itself for ``prediction="u"``; for
    ``"x"`` (``fn`` is a clean-chunk estimate) ``(z - fn(z, r, t)) / max(t, t_floor)``."""
    if prediction == "u":
        return fn

    def velocity(z: torch.Tensor, r: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return (z - fn(z, r, t)) / _bcast(t.clamp(min=t_floor))

    return velocity


@functools.cache
def _load_jvp_decompositions() -> None:
    """Imports the forward-mode rules the first ``torch.func.jvp`` loads: torch builds them
    with ``torch.jit.script``, which torch >= 2.9 marks deprecated, so the first training step
    would print torch's own FutureWarning to every user. Loaded once, without it."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=FutureWarning, module=r"torch\.jit")
        import torch._decomp.decompositions_for_jvp  # noqa: F401


def meanflow_target(
    u_fn: VelocityFn, z: torch.Tensor, r: torch.Tensor, t: torch.Tensor, v: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(u, u_tgt)``: the prediction ``u(z, r, t)`` (differentiable) and the MeanFlow target
    ``sg(v - (t - r) * du/dt)``, ``du/dt`` by one forward-mode JVP along ``(v, 0, 1)``."""
    _load_jvp_decompositions()
    out = torch.func.jvp(u_fn, (z, r, t), (v, torch.zeros_like(r), torch.ones_like(t)))
    u, dudt = out[0], out[1]
    u_tgt = (v - _bcast(t - r) * dudt).detach()
    return u, u_tgt


def imf_compound_velocity(
    u_fn: VelocityFn,
    z: torch.Tensor,
    r: torch.Tensor,
    t: torch.Tensor,
    v_own: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(u, V)``: Improved MeanFlow's prediction ``u(z, r, t)`` (differentiable) and its
    instantaneous velocity ``V = u + (t - r) sg(du/dt)``, ``du/dt`` the JVP along
    ``(sg(u(z, t, t)), 0, 1)``: the field's own marginal velocity as the tangent (``v_own``,
    computed here when not given)."""
    if v_own is None:
        with torch.no_grad():
            v_own = u_fn(z, t, t)
    _load_jvp_decompositions()
    out = torch.func.jvp(u_fn, (z, r, t), (v_own, torch.zeros_like(r), torch.ones_like(t)))
    u, dudt = out[0], out[1]
    return u, u + _bcast(t - r) * dudt.detach()


def guided(
    model: nn.Module,
    horizon_s: torch.Tensor,
    ctx: Context,
    null_ctx: Context | None = None,
    guidance_scale: float = 1.0,
) -> VelocityFn:
    """The network with its conditioning bound, guided with scale ``guidance_scale``: conditional
    and null rows in one batched forward pass when a null context is given, or, for a network
    that takes the guidance scale as an input (``model.cfg.guidance_input``), one unguided pass
    told ``w = guidance_scale``. Returns the raw network output (see :func:`as_velocity`)."""
    if getattr(getattr(model, "cfg", None), "guidance_input", False):
        w = torch.full_like(horizon_s, float(guidance_scale))

        def conditioned(z: torch.Tensor, r: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            out: torch.Tensor = model(z, r, t, horizon_s, ctx, guidance_scale=w)
            return out

        return conditioned
    if null_ctx is None or guidance_scale == 1.0:

        def plain(z: torch.Tensor, r: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            out: torch.Tensor = model(z, r, t, horizon_s, ctx)
            return out

        return plain
    both = Context.cat(ctx, null_ctx)
    h2 = horizon_s.repeat(2)

    def fn(z: torch.Tensor, r: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = model(z.repeat(2, 1, 1), r.repeat(2), t.repeat(2), h2, both)
        cond, null = out.chunk(2)
        return null + guidance_scale * (cond - null)

    return fn


def _cosine_alpha_bar(steps: int) -> torch.Tensor:
    """``alpha_bar[k]``, ``k = 0..steps-1``, of the cosine schedule (Nichol & Dhariwal)."""
    s = 0.008
    x = torch.arange(steps + 1, dtype=torch.float64) / steps
    f = torch.cos((x + s) / (1 + s) * math.pi / 2) ** 2
    betas = (1 - f[1:] / f[:-1]).clamp(max=0.999)
    return torch.cumprod(1 - betas, dim=0).float()


class Objective:
    """Loss and sampler of one objective kind (see the module docstring)."""

    def __init__(self, cfg: ObjectiveConfig) -> None:
        cfg.validate()
        self.cfg = cfg
        self.alpha_bar = _cosine_alpha_bar(cfg.diffusion_steps)

    # ----------------------------------------------------------------------------------------
    # Training
    # ----------------------------------------------------------------------------------------
    def loss(
        self,
        model: nn.Module,
        x: torch.Tensor,
        horizon_s: torch.Tensor,
        ctx: Context,
        guidance: GuidanceContext | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """Scalar loss of a batch of target chunks ``x`` ``[B, K, D]`` and its metrics."""
        kind = self.cfg.kind
        if kind == "meanflow":
            return self._meanflow_loss(model, x, horizon_s, ctx, guidance, generator)
        if kind == "imf":
            return self._imf_loss(model, x, horizon_s, ctx, guidance, generator)
        b = x.shape[0]
        if kind == "regression":
            t1 = torch.ones(b, device=x.device)
            pred = model(torch.zeros_like(x), t1, t1, horizon_s, ctx)
            err = ((pred - x) ** 2).flatten(1).sum(1)
            return err.mean(), {"mse": float(err.mean().detach())}
        eps = torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
        if kind == "cfm":
            _, t = sample_flow_times(b, self.cfg, x.device, generator)
            z = (1 - _bcast(t)) * x + _bcast(t) * eps
            pred = model(z, t, t, horizon_s, ctx)
            if self.cfg.prediction == "x":  # (t^2 times the v-error) = the x-error
                err = ((pred - x) ** 2).flatten(1).sum(1)
            else:
                err = ((pred - (eps - x)) ** 2).flatten(1).sum(1)
            return err.mean(), {"mse": float(err.mean().detach())}
        # diffusion (epsilon prediction)
        n = self.cfg.diffusion_steps
        k = torch.randint(0, n, (b,), generator=generator, device=x.device)
        ab = self.alpha_bar.to(x.device)[k]
        z = _bcast(ab.sqrt()) * x + _bcast((1 - ab).sqrt()) * eps
        tk = (k.float() + 1) / n
        pred = model(z, tk, tk, horizon_s, ctx)
        err = ((pred - eps) ** 2).flatten(1).sum(1)
        return err.mean(), {"mse": float(err.mean().detach())}

    def _velocity(self, fn: VelocityFn) -> VelocityFn:
        return as_velocity(fn, self.cfg.prediction, self.cfg.x_t_floor)

    def _weighted(self, err: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Per-sample errors ``[B]`` of the velocity -> the scalar loss: times ``t^2`` (data
        units) for ``prediction="x"``, then the adaptive weight ``1 / sg(err + eps)^p``."""
        if self.cfg.prediction == "x":
            err = err * t.clamp(min=self.cfg.x_t_floor) ** 2
        if self.cfg.adaptive_p > 0:
            w = 1.0 / (err.detach() + self.cfg.adaptive_eps) ** self.cfg.adaptive_p
            return (w * err).mean()
        return err.mean()

    def _noised(
        self, x: torch.Tensor, generator: torch.Generator | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(r, t, eps, z_t)`` of a batch of chunks ``x`` for the MeanFlow losses."""
        r, t = sample_flow_times(x.shape[0], self.cfg, x.device, generator)
        eps = torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
        return r, t, eps, (1 - _bcast(t)) * x + _bcast(t) * eps

    def _meanflow_loss(
        self,
        model: nn.Module,
        x: torch.Tensor,
        horizon_s: torch.Tensor,
        ctx: Context,
        guidance: GuidanceContext | None,
        generator: torch.Generator | None,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        cfg = self.cfg
        r, t, eps, z = self._noised(x, generator)
        v = eps - x
        if cfg.guidance == "folded":
            if guidance is None:
                raise ValueError("objective.guidance='folded' needs the GuidanceContext")
            with torch.no_grad():
                u_c = self._velocity(lambda z_, r_, t_: model(z_, r_, t_, horizon_s, guidance.cond))
                u_n = self._velocity(lambda z_, r_, t_: model(z_, r_, t_, horizon_s, guidance.null))
                vc, vn = u_c(z, t, t), u_n(z, t, t)
            v_g = cfg.folded_w * v + cfg.folded_kappa * vc
            v_g = v_g + (1 - cfg.folded_w - cfg.folded_kappa) * vn
            v = torch.where(_bcast(guidance.dropped), v, v_g)  # null rows keep the plain v
        u_fn = self._velocity(lambda z_, r_, t_: model(z_, r_, t_, horizon_s, ctx))
        u, u_tgt = meanflow_target(u_fn, z, r, t, v)
        err = ((u - u_tgt) ** 2).flatten(1).sum(1)
        loss = self._weighted(err, t)
        return loss, {"mse": float(err.mean().detach()), "r_neq_t": float((r < t).float().mean())}

    def _imf_loss(
        self,
        model: nn.Module,
        x: torch.Tensor,
        horizon_s: torch.Tensor,
        ctx: Context,
        guidance: GuidanceContext | None,
        generator: torch.Generator | None,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        cfg = self.cfg
        if guidance is None:
            raise ValueError("objective.kind='imf' needs the GuidanceContext (null rows)")
        b = x.shape[0]
        r, t, eps, z = self._noised(x, generator)
        draw = 1.0 + (cfg.imf_w_max - 1.0) * torch.rand(b, generator=generator, device=x.device)
        w = torch.where(guidance.dropped, torch.ones_like(draw), draw)
        ones = torch.ones_like(w)
        u_fn = self._velocity(
            lambda z_, r_, t_: model(z_, r_, t_, horizon_s, ctx, guidance_scale=w)
        )
        with torch.no_grad():
            # The tangent (the network's own marginal velocity at this row's w) and the null
            # velocity of the guided target, in one batched pass.
            both = Context.cat(ctx, guidance.null)
            h2, z2, t2 = horizon_s.repeat(2), z.repeat(2, 1, 1), t.repeat(2)
            w2 = torch.cat([w, ones])
            out = self._velocity(lambda z_, r_, t_: model(z_, r_, t_, h2, both, guidance_scale=w2))(
                z2, t2, t2
            )
            v_tan, v_null = out.chunk(2)
        v_tgt = _bcast(w) * (eps - x) + _bcast(1 - w) * v_null
        _, big_v = imf_compound_velocity(u_fn, z, r, t, v_own=v_tan)
        err = ((big_v - v_tgt) ** 2).flatten(1).sum(1)
        loss = self._weighted(err, t)
        return loss, {"mse": float(err.mean().detach()), "r_neq_t": float((r < t).float().mean())}

    # ----------------------------------------------------------------------------------------
    # Sampling
    # ----------------------------------------------------------------------------------------
    @torch.no_grad()
    def sample(
        self,
        model: nn.Module,
        horizon_s: torch.Tensor,
        ctx: Context,
        null_ctx: Context | None = None,
        nfe: int | None = None,
        guidance_scale: float | None = None,
        noise: torch.Tensor | None = None,
        shape: tuple[int, int, int] | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Chunks ``[B, K, D]`` (normalised) with ``nfe`` network evaluations per chunk.

        ``noise`` ``[B, K, D]`` is ``z_1`` (drawn when None, with ``shape``); guidance uses
        ``null_ctx`` with scale ``guidance_scale`` (default: the config's; folded guidance: 1).
        """
        cfg = self.cfg
        k = cfg.nfe if nfe is None else nfe
        if k < 1:
            raise ValueError(f"nfe: must be >= 1, got {k}")
        if guidance_scale is None:
            guidance_scale = 1.0 if cfg.guidance == "folded" else cfg.guidance_scale
        fn = guided(model, horizon_s, ctx, null_ctx, guidance_scale)
        if noise is None:
            if shape is None:
                raise ValueError("shape: needed when no noise is given")
            noise = torch.randn(shape, generator=generator, device=horizon_s.device)
        return self.integrate(fn, noise, k)

    def integrate(self, fn: VelocityFn, noise: torch.Tensor, nfe: int) -> torch.Tensor:
        """Chunks ``[B, K, D]`` (normalised) from ``noise`` ``z_1`` with ``nfe`` calls of the
        bound network ``fn`` (already guided, if wanted): the sampler of :meth:`sample`, without
        the conditioning. Traceable (the export traces it with ``nfe`` unrolled). ``fn`` is the
        raw network output; with ``prediction="x"`` it is turned into the velocity here."""
        cfg = self.cfg
        if cfg.kind in ("meanflow", "imf", "cfm"):
            fn = self._velocity(fn)
        k = nfe
        if k < 1:
            raise ValueError(f"nfe: must be >= 1, got {k}")
        z = noise
        b = z.shape[0]
        ones = torch.ones(b, device=z.device, dtype=z.dtype)
        if cfg.kind == "regression":
            return fn(torch.zeros_like(z), ones, ones)
        if cfg.kind == "diffusion":
            return self._ddim(fn, z, k)
        grid = torch.linspace(1.0, 0.0, k + 1, device=z.device, dtype=z.dtype)
        for i in range(k):
            t, r = grid[i] * ones, grid[i + 1] * ones
            if cfg.kind in ("meanflow", "imf"):
                z = z - _bcast(t - r) * fn(z, r, t)
            else:  # cfm: Euler on the instantaneous velocity
                z = z - _bcast(t - r) * fn(z, t, t)
        return z

    def _ddim(self, fn: VelocityFn, z: torch.Tensor, k: int) -> torch.Tensor:
        n = self.cfg.diffusion_steps
        k = min(k, n)
        ab = self.alpha_bar.to(z.device)
        steps = torch.linspace(n - 1, 0, k, device=z.device).round().long()
        b = z.shape[0]
        for i, s in enumerate(steps.tolist()):
            tk = torch.full((b,), (s + 1) / n, device=z.device, dtype=z.dtype)
            eps = fn(z, tk, tk)
            a = ab[s]
            x0 = ((z - (1 - a).sqrt() * eps) / a.sqrt()).clamp(-1.0, 1.0)
            if i + 1 < len(steps):
                a_next = ab[int(steps[i + 1])]
                eps = (z - a.sqrt() * x0) / (1 - a).sqrt()
                z = a_next.sqrt() * x0 + (1 - a_next).sqrt() * eps
            else:
                z = x0
        return z
