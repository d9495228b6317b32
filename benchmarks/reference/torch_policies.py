"""InFuser, SB and NDP written independently in PyTorch on torchcde/torchdiffeq.

The peer a user would otherwise write: the same architectures and widths as
`infuser` (10-layer ResNet F_s, 4-layer fusion F_o and decoder F_u, bottleneck CDE
field, DMP), each control interval's natural cubic spline from
`torchcde.natural_cubic_coeffs`, and torchdiffeq's fixed-grid "rk4" (Kutta's 3/8
rule) with one step per sample gap. The BC loss is the same augmented cost state.
Only the benchmarks use it; PyTorch is not a dependency of the package.

`from_infuser(policy)` copies an `infuser` policy's weights and normaliser in, so the
two can be checked to compute the same function.
"""

from __future__ import annotations

import numpy as np
import torch
import torchcde
import torchdiffeq
from torch import nn


def mlp(din: int, dout: int, width: int, layers: int, final=None) -> nn.Sequential:
    sizes = [din] + [width] * (layers - 1) + [dout]
    mods: list[nn.Module] = []
    for i in range(layers):
        mods.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < layers - 1:
            mods.append(nn.ReLU())
    if final is not None:
        mods.append(final)
    return nn.Sequential(*mods)


class Block(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1)
        self.skip = (
            nn.Conv2d(cin, cout, 1, stride) if stride != 1 or cin != cout else None
        )

    def forward(self, h):
        out = self.conv2(torch.relu(self.conv1(h)))
        return torch.relu(out + (h if self.skip is None else self.skip(h)))


class Encoder(nn.Module):
    def __init__(self, channels: int, width: int, embed: int, stem_stride: int):
        super().__init__()
        self.stem = nn.Conv2d(channels, width, 3, stem_stride, 1)
        widths, strides = (width, width, 2 * width, 2 * width), (1, 2, 2, 2)
        blocks, cin = [], width
        for cout, s in zip(widths, strides, strict=True):
            blocks.append(Block(cin, cout, s))
            cin = cout
        self.blocks = nn.Sequential(*blocks)
        self.head = nn.Linear(cin, embed)

    def forward(self, image):  # (B, C, H, W), normalised
        h = self.blocks(torch.relu(self.stem(image)))
        return self.head(h.mean(dim=(2, 3)))


class Policy(nn.Module):
    """The parts every model shares, and the normaliser."""

    def __init__(self, cfg):
        super().__init__()
        e, n = cfg.encoder.embed, cfg.sensor_dim
        self.cfg = cfg
        self.n = n
        self.m = cfg.action.out_dim
        self.encoder = Encoder(
            cfg.image_shape[2], cfg.encoder.width, e, cfg.encoder.stem_stride
        )
        self.fusion_net = mlp(e + n, cfg.fusion_out, cfg.fusion_width, cfg.layers)
        self.latent = cfg.fusion_out + n
        for name, size in (("image", cfg.image_shape[2]), ("x", n), ("u", self.m)):
            self.register_buffer(f"{name}_mean", torch.zeros(size))
            self.register_buffer(f"{name}_std", torch.ones(size))

    def fusion(self, zs, x):
        return torch.cat([self.fusion_net(torch.cat([zs, x], -1)), x], -1)

    def embed(self, pixels):  # (B, H, W, C) uint8 or [0, 255]
        img = (pixels.float() / 255.0 - self.image_mean) / self.image_std
        return self.encoder(img.permute(0, 3, 1, 2))

    def interval_path(self, tau, xn):
        X = torch.cat([xn, tau.view(1, -1, 1).expand(xn.shape[0], -1, 1)], -1)
        return torchcde.CubicSpline(torchcde.natural_cubic_coeffs(X, t=tau), t=tau)

    def loss_density(self, raw, target):
        return ((raw - target) ** 2).sum(-1)


def _uhat(target, t):
    """The piecewise-linear interpolant of the targets at integer tau, at time t."""
    T = target.shape[1]
    k = int(min(max(int(torch.floor(t)), 0), max(T - 2, 0)))
    frac = torch.clamp(t - k, 0.0, 1.0)
    nxt = min(k + 1, T - 1)
    return target[:, k] + frac * (target[:, nxt] - target[:, k])


class InFuser(Policy):
    def __init__(self, cfg):
        super().__init__(cfg)
        self.fo = cfg.fusion_out
        self.field = mlp(
            cfg.encoder.embed + self.latent,
            self.fo * (self.n + 1),
            cfg.cde_bottleneck,
            2,
            final=nn.Tanh(),
        )
        self.decode = mlp(self.latent, self.m, cfg.decoder_width, cfg.layers)
        eye = torch.cat([torch.eye(self.n), torch.zeros(self.n, 1)], 1)
        self.register_buffer("eye", eye)

    def matrix(self, zs, z):
        top = self.field(torch.cat([zs, z], -1)).view(-1, self.fo, self.n + 1)
        return torch.cat([top, self.eye.expand(z.shape[0], -1, -1)], 1)

    def start(self, zs, xn0):
        return self.fusion(zs, xn0)

    def output(self, zs, state):
        return self.decode(state)

    def advance(self, zs, state, tau, xn, target=None):
        """One interval; with `target`, the state carries the running cost."""
        path = self.interval_path(tau, xn)
        d = self.latent
        model = self

        class Field(nn.Module):
            def forward(self, t, y):
                mat = model.matrix(zs, y[:, :d])
                if target is None:
                    return mat
                cost = model.loss_density(model.decode(y[:, :d]), _uhat(target, t))
                row = torch.zeros(y.shape[0], 1, mat.shape[-1])
                row[:, 0, -1] = cost
                return torch.cat([mat, row], 1)

        y0 = (
            state
            if target is None
            else torch.cat([state, torch.zeros(len(state), 1)], 1)
        )
        y = torchcde.cdeint(path, Field(), y0, tau, adjoint=False, method="rk4")[:, -1]
        if target is None:
            return y, None
        return y[:, :d], y[:, d]


class SB(Policy):
    def __init__(self, cfg):
        super().__init__(cfg)
        self.decode = mlp(self.latent, self.m, cfg.decoder_width, cfg.layers)

    def start(self, zs, xn0):
        return xn0

    def output(self, zs, state):
        return self.decode(self.fusion(zs, state))

    def advance(self, zs, state, tau, xn, target=None):
        if target is None:
            return xn[:, -1], None
        path = self.interval_path(tau, xn)
        n = self.n

        def cost(t, c):
            X, dX = path.evaluate(t), path.derivative(t)
            raw = self.decode(self.fusion(zs, X[:, :n]))
            return self.loss_density(raw, _uhat(target, t)) * dX[:, -1]

        c = torchdiffeq.odeint(cost, torch.zeros(len(state)), tau, method="rk4")
        return xn[:, -1], c[-1]


class NDP(Policy):
    def __init__(self, cfg):
        super().__init__(cfg)
        c = cfg.ndp
        m, din = self.m, cfg.encoder.embed + self.n
        self.c = c
        self.decode = mlp(self.latent, 2 * m, cfg.decoder_width, cfg.layers)
        self.goal = mlp(din, m, cfg.fusion_width, 2)
        self.weights = mlp(din, m * c.basis, cfg.fusion_width, 2)
        centres = np.exp(-c.alpha_phi * np.linspace(0.0, c.horizon, c.basis))
        gaps = np.abs(np.diff(centres))
        gaps = np.concatenate([gaps, gaps[-1:]]) if c.basis > 1 else np.ones(1)
        self.register_buffer("centres", torch.tensor(centres, dtype=torch.float32))
        self.register_buffer("widths", torch.tensor(1.0 / gaps**2, dtype=torch.float32))

    def start(self, zs, xn0):
        m = self.m
        uv = self.decode(self.fusion(zs, xn0))
        inp = torch.cat([zs, xn0], -1)
        W = self.weights(inp).view(-1, m, self.c.basis)
        # The DMP's constants ride along with its moving parts (u, v, phi).
        return {
            "y": torch.cat([uv, torch.ones(len(zs), 1)], -1),
            "g": self.goal(inp),
            "W": W,
            "u0": uv[:, :m],
        }

    def output(self, zs, state):
        return state["y"][:, : self.m]

    def advance(self, zs, state, tau, xn, target=None):
        m, c = self.m, self.c
        path = self.interval_path(tau, xn)
        g, W, u0 = state["g"], state["W"], state["u0"]

        def rhs(t, y):
            u, v, phi = y[:, :m], y[:, m : 2 * m], y[:, 2 * m : 2 * m + 1]
            rate = path.derivative(t)[:, -1:]
            psi = torch.exp(-self.widths * (phi - self.centres) ** 2)
            scale = phi / (psi.sum(-1, keepdim=True) + 1e-10)
            force = scale * torch.einsum("bmk,bk->bm", W, psi) * (g - u0)
            acc = c.alpha_u * (c.beta * (g - u) - v) + force
            parts = [v * rate, acc * rate, -c.alpha_phi * phi * rate]
            if target is not None:
                cost = self.loss_density(u, _uhat(target, t))[:, None] * rate
                parts.append(cost)
            return torch.cat(parts, -1)

        y0 = state["y"]
        if target is not None:
            y0 = torch.cat([y0, torch.zeros(len(y0), 1)], -1)
        y = torchdiffeq.odeint(rhs, y0, tau, method="rk4")[-1]
        new = {**state, "y": y[:, : 2 * m + 1]}
        return new, (None if target is None else y[:, -1])


MODELS = {"infuser": InFuser, "sb": SB, "ndp": NDP}


def window_loss(policy: Policy, pixels, tau, x, u, N: int, penalty_weight=0.0):
    """Mean over the batch of (1/T) * integral_0^{T-1} l dtau, as infuser's loss.
    tau (K,) is shared by the batch; x (B, K, n) raw; u (B, T, m) raw."""
    zs = policy.embed(pixels)
    xn = (x - policy.x_mean) / policy.x_std
    target = (u - policy.u_mean) / policy.u_std
    T = u.shape[1]
    state = policy.start(zs, xn[:, 0])
    if T == 1:
        per = policy.loss_density(policy.output(zs, state), target[:, 0])
    else:
        per = torch.zeros(len(x))
        for k in range(T - 1):
            seg = slice(k * N, (k + 1) * N + 1)
            state, cost = policy.advance(zs, state, tau[seg], xn[:, seg], target)
            per = per + cost
        per = per / T
    loss = per.mean()
    if penalty_weight and isinstance(policy, InFuser):
        loss = loss + penalty_weight * sum(
            (p**2).sum() for p in policy.field.parameters()
        )
    return loss


def window_outputs(policy: Policy, pixels, tau, x, N: int):
    """Raw outputs at the T action times of each window, (B, T, out)."""
    zs = policy.embed(pixels)
    xn = (x - policy.x_mean) / policy.x_std
    state = policy.start(zs, xn[:, 0])
    outs = [policy.output(zs, state)]
    for k in range((x.shape[1] - 1) // N):
        seg = slice(k * N, (k + 1) * N + 1)
        state, _ = policy.advance(zs, state, tau[seg], xn[:, seg])
        outs.append(policy.output(zs, state))
    return torch.stack(outs, 1)


class Online:
    """The reference's online form: one interval per call, batch 1."""

    def __init__(self, policy: Policy):
        self.policy = policy

    @torch.inference_mode()
    def start(self, pixels, x0):
        p = self.policy
        self.zs = p.embed(pixels[None])
        xn = (x0[None] - p.x_mean) / p.x_std
        self.state = p.start(self.zs, xn)
        self.tau, self.xn = torch.zeros(1), xn
        return p.output(self.zs, self.state)[0]

    @torch.inference_mode()
    def step(self, tau, x):
        p = self.policy
        xn = (x[None] - p.x_mean) / p.x_std
        taus = torch.cat([self.tau, tau])
        xs = torch.cat([self.xn[:, None], xn], 1)
        self.state, _ = p.advance(self.zs, self.state, taus, xs)
        self.tau, self.xn = tau[-1:], xn[:, -1]
        return p.output(self.zs, self.state)[0]


# --------------------------------------------------------------------------- weights


def _t(a) -> torch.Tensor:
    return torch.tensor(np.asarray(a), dtype=torch.float32)


def _copy_linear(dst: nn.Linear, src) -> None:
    dst.weight.data = _t(src.weight)
    dst.bias.data = _t(src.bias)


def _copy_mlp(dst: nn.Sequential, src) -> None:
    linears = [m for m in dst if isinstance(m, nn.Linear)]
    if len(linears) != len(src.layers):
        raise ValueError(f"MLP depth {len(linears)} != {len(src.layers)}")
    for d, s in zip(linears, src.layers, strict=True):
        _copy_linear(d, s)


def _copy_conv(dst: nn.Conv2d, src) -> None:
    dst.weight.data = _t(src.weight)
    dst.bias.data = _t(src.bias).reshape(-1)


def from_infuser(policy) -> Policy:
    """A reference model holding the same weights as an `infuser` policy."""
    cfg = policy.config
    if cfg.model not in MODELS:
        raise ValueError(f"No reference for {cfg.model!r}; have {sorted(MODELS)}.")
    if cfg.action.binary:
        raise ValueError("The reference covers continuous actions only.")
    ref = MODELS[cfg.model](cfg)
    enc, src = ref.encoder, policy.encoder
    _copy_conv(enc.stem, src.stem)
    for d, s in zip(enc.blocks, src.blocks, strict=True):
        _copy_conv(d.conv1, s.conv1)
        _copy_conv(d.conv2, s.conv2)
        if s.skip is not None:
            _copy_conv(d.skip, s.skip)
    _copy_linear(enc.head, src.head)
    _copy_mlp(ref.fusion_net, policy.fusion.net)
    _copy_mlp(ref.decode, policy.decode)
    if cfg.model == "infuser":
        _copy_mlp(ref.field, policy.field)
    if cfg.model == "ndp":
        _copy_mlp(ref.goal, policy.goal)
        _copy_mlp(ref.weights, policy.weights)
    norm = policy.norm
    for name in ("image", "x", "u"):
        getattr(ref, f"{name}_mean").copy_(_t(getattr(norm, f"{name}_mean")))
        getattr(ref, f"{name}_std").copy_(_t(getattr(norm, f"{name}_std")))
    return ref
