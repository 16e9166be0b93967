"""Generative methods on the same network: rectified flow, DDPM/DDIM, MeanFlow, alpha-Flow.

Each method is a training loss and a sampler around ``model(x, t)``: x (B, T, Da) in the policy's normalised
action space, t (B, n_times) in [0, 1]. Time runs from noise (t = 0) to data (t = 1). All samplers are
equivariant maps of the initial noise x0 (and, for DDPM, of the per-step noise) given an equivariant model.
A loss's randomness is x0 and ``u`` (B, 3) uniforms in [0, 1) (its times), both drawn per sample by the training
data (DemoDataset's sample_noise), or ``u`` here when not given.
"""

from __future__ import annotations

import math
from typing import Callable

import torch

Model = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def _uniforms(u: torch.Tensor | None, a: torch.Tensor) -> torch.Tensor:
    """The loss's per-sample uniforms (B, 3): the given ones, else drawn here."""
    return torch.rand(a.shape[0], 3, device=a.device, dtype=a.dtype) if u is None else u.to(a.dtype)


def _expand(t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return t.view(-1, *([1] * (x.dim() - 1)))


class RectifiedFlow:
    """x_t = (1 - t) x0 + t a, velocity a - x0; Euler steps from t = 0 to 1.

    ``prediction`` is what the network outputs: "sample", the clean chunk a_hat, whose velocity is
    (a_hat - x_t) / (1 - t) (trained on |a_hat - a|^2; the last Euler step lands on a_hat), or "velocity", a - x0
    itself. Same path and ODE; "sample" spares the network re-creating the noise x0, which dominates a - x0
    (docs/training.md: U-Net on 8 fixed windows, 1,000 steps, 7.7 mm -> 0.7 mm sampled position error).
    """

    n_times = 1
    PREDICTIONS = ("sample", "velocity")

    def __init__(self, steps: int, prediction: str = "sample"):
        if prediction not in self.PREDICTIONS:
            raise ValueError(f"rectified flow prediction must be one of {self.PREDICTIONS}, got {prediction!r}")
        self.steps, self.prediction = steps, prediction

    def loss(self, model: Model, a: torch.Tensor, x0: torch.Tensor, u: torch.Tensor | None = None) -> torch.Tensor:
        t = _uniforms(u, a)[:, 0]
        xt = (1 - _expand(t, a)) * x0 + _expand(t, a) * a
        target = a if self.prediction == "sample" else a - x0
        return (model(xt, t[:, None]) - target).pow(2).mean()

    def sample(self, model: Model, x0: torch.Tensor, step_noise=None) -> torch.Tensor:
        x, dt = x0, 1.0 / self.steps
        for i in range(self.steps):
            t = torch.full((x.shape[0], 1), i * dt, device=x.device, dtype=x.dtype)
            out = model(x, t)
            x = x + dt * ((out - x) / (1 - i * dt) if self.prediction == "sample" else out)
        return x


class Diffusion:
    """DDPM (ancestral) or DDIM (eta = 0) with the squared-cosine schedule.

    ``prediction`` is what the network outputs: "sample", the clean chunk a_hat (as DP3's code), or "epsilon", the
    noise (as Diffusion Policy). With this schedule sqrt(alpha_bar) at the first sampling step is 4.9e-4, so an
    epsilon prediction's clean-chunk estimate (x - sqrt(1 - alpha_bar) eps) / sqrt(alpha_bar) multiplies the
    network's error by ~2,000 (Diffusion Policy clips it to its [-1, 1] action range, which unit-RMS positions do not
    have): a DP3 trained with it on StackBlocks sampled positions 13.6 m off (every pose unreachable); "sample"
    needs no division by it. The model sees t = k / K for diffusion step k. ``step_noise`` (B, steps, T, Da) fixes
    DDPM's per-step noise (for reproducible or rotated samples); without it the noise is drawn with torch's RNG.
    """

    n_times = 1
    PREDICTIONS = ("sample", "epsilon")

    def __init__(self, train_steps: int, steps: int, deterministic: bool, prediction: str = "sample"):
        if prediction not in self.PREDICTIONS:
            raise ValueError(f"DDPM/DDIM prediction must be one of {self.PREDICTIONS}, got {prediction!r}")
        self.K, self.steps, self.deterministic, self.prediction = train_steps, steps, deterministic, prediction
        s = 0.008
        f = torch.cos((torch.arange(train_steps + 1, dtype=torch.float64) / train_steps + s) / (1 + s) * math.pi / 2) ** 2
        betas = (1 - f[1:] / f[:-1]).clamp(max=0.999)
        self.alpha_bar = torch.cumprod(1 - betas, 0)  # alpha_bar[k] after k+1 noising steps

    def _ab(self, k: torch.Tensor | int, like: torch.Tensor) -> torch.Tensor:
        return self.alpha_bar.to(like)[k]

    def loss(self, model: Model, a: torch.Tensor, x0: torch.Tensor, u: torch.Tensor | None = None) -> torch.Tensor:
        k = (_uniforms(u, a)[:, 0] * self.K).long().clamp(max=self.K - 1)  # uniform over 0 .. K-1
        ab = _expand(self._ab(k, a), a)
        xk = ab.sqrt() * a + (1 - ab).sqrt() * x0
        target = a if self.prediction == "sample" else x0
        return (model(xk, (k.to(a.dtype) / self.K)[:, None]) - target).pow(2).mean()

    def sample(self, model: Model, x0: torch.Tensor, step_noise: torch.Tensor | None = None) -> torch.Tensor:
        ks = torch.linspace(self.K - 1, 0, self.steps).round().long().tolist()
        x = x0
        for i, k in enumerate(ks):
            k_prev = ks[i + 1] if i + 1 < len(ks) else -1
            ab = self._ab(k, x)
            ab_prev = self._ab(k_prev, x) if k_prev >= 0 else torch.ones((), dtype=x.dtype, device=x.device)
            out = model(x, torch.full((x.shape[0], 1), k / self.K, dtype=x.dtype, device=x.device))
            if self.prediction == "sample":
                a_hat, eps = out, (x - ab.sqrt() * out) / (1 - ab).sqrt()
            else:
                a_hat, eps = (x - (1 - ab).sqrt() * out) / ab.sqrt(), out
            if self.deterministic:  # DDIM, eta = 0
                x = ab_prev.sqrt() * a_hat + (1 - ab_prev).sqrt() * eps
            else:  # DDPM posterior q(x_{k_prev} | x_k, a_hat)
                beta = 1 - ab / ab_prev
                mean = (ab_prev.sqrt() * beta * a_hat + (1 - beta).sqrt() * (1 - ab_prev) * x) / (1 - ab)
                if k_prev >= 0:
                    z = step_noise[:, i] if step_noise is not None else torch.randn_like(x)
                    x = mean + (beta * (1 - ab_prev) / (1 - ab)).sqrt() * z
                else:
                    x = mean
        return x


class MeanFlow:
    """Average velocity u(x_t, r, t) = 1/(t - r) int_r^t v; sampling in one step: a = x0 + u(x0, 0, 1).

    Training target (MeanFlow identity): u = v - (t - r) d/dt u, the total derivative along the path computed
    by forward-mode AD (jvp) with tangents (v, 0, 1). alpha-Flow replaces that derivative by a consistency
    target: alpha v + (1 - alpha) u(x_s, r, s) with s = alpha r + (1 - alpha) t, x_s = x_t - (t - s) v;
    alpha = 1 is trajectory flow matching, alpha -> 0 recovers MeanFlow.
    """

    n_times = 2

    def __init__(self, steps: int, ratio: float, alpha: float | None = None):
        self.steps, self.ratio, self.alpha = steps, ratio, alpha

    def _times(self, a: torch.Tensor, u: torch.Tensor | None):
        u = _uniforms(u, a)
        t, r = torch.maximum(u[:, 0], u[:, 1]), torch.minimum(u[:, 0], u[:, 1])
        r = torch.where(u[:, 2] < self.ratio, r, t)
        return r, t

    def loss(self, model: Model, a: torch.Tensor, x0: torch.Tensor, u: torch.Tensor | None = None) -> torch.Tensor:
        r, t = self._times(a, u)
        v = a - x0
        xt = (1 - _expand(t, a)) * x0 + _expand(t, a) * a
        times = lambda r_, t_: torch.stack([r_, t_], dim=-1)
        if self.alpha is None:
            u, dudt = torch.func.jvp(lambda x, rr, tt: model(x, times(rr, tt)), (xt, r, t),
                                     (v, torch.zeros_like(r), torch.ones_like(t)))
            target = v - _expand(t - r, a) * dudt
        else:
            u = model(xt, times(r, t))
            s = self.alpha * r + (1 - self.alpha) * t
            xs = xt - _expand(t - s, a) * v
            with torch.no_grad():
                u_rs = model(xs, times(r, s))
            target = self.alpha * v + (1 - self.alpha) * u_rs
            target = torch.where(_expand(r == t, a), v, target)  # r = t: the instantaneous velocity itself
        return (u - target.detach()).pow(2).mean()

    def sample(self, model: Model, x0: torch.Tensor, step_noise=None) -> torch.Tensor:
        x, dt = x0, 1.0 / self.steps
        for i in range(self.steps):
            r = torch.full((x.shape[0],), i * dt, dtype=x.dtype, device=x.device)
            x = x + dt * model(x, torch.stack([r, r + dt], dim=-1))
        return x


def make_method(cfg) -> RectifiedFlow | Diffusion | MeanFlow:
    """The generative method named by ``cfg.method`` (an E3FlowConfig)."""
    if cfg.method == "rectified_flow":
        return RectifiedFlow(cfg.steps, cfg.prediction)
    if cfg.method in ("ddpm", "ddim"):
        return Diffusion(cfg.num_train_timesteps, cfg.steps, deterministic=cfg.method == "ddim",
                         prediction=cfg.prediction)
    if cfg.method == "meanflow":
        return MeanFlow(cfg.steps, cfg.meanflow_ratio)
    return MeanFlow(cfg.steps, cfg.meanflow_ratio, alpha=cfg.alpha)
