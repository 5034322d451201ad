"""The latent OOD score of the paper's typicality table (Appendix D.3).

A flow-matching vector field ``q(z_tau, tau)`` is trained on encoded training frames to
transport them to N(0, I): ``z_tau = z + tau (w - z)``, target ``w - z``. A generated
latent's Gaussian endpoint is predicted in one step from ``tau = 0``,
``w_hat = z + q(z, 0)``, and its OOD score is ``||w_hat||^2`` (about the latent dimension
for in-distribution latents, larger for latents far from the training data).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn as nn

from pipeline.training.loop import Loop

FORMAT = "pipeline.latent_flow_density/1"


@dataclass
class DensitySpec:
    dim: int
    width: int = 256
    depth: int = 3


class FlowDensity(nn.Module):
    def __init__(self, spec: DensitySpec):
        super().__init__()
        self.spec = spec
        layers: list[nn.Module] = [nn.Linear(spec.dim + 16, spec.width), nn.SiLU()]
        for _ in range(spec.depth - 1):
            layers += [nn.Linear(spec.width, spec.width), nn.SiLU()]
        layers.append(nn.Linear(spec.width, spec.dim))
        self.net = nn.Sequential(*layers)
        self.register_buffer("freqs", torch.arange(1, 9).float() * torch.pi)

    def forward(self, z: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        t = tau[:, None] * self.freqs[None]
        return self.net(torch.cat([z, t.sin(), t.cos()], dim=1))

    @torch.no_grad()
    def score(self, z: torch.Tensor) -> torch.Tensor:
        """``(N, ...) latents -> (N,)`` OOD scores ``||z + q(z, 0)||^2``."""
        f = z.reshape(z.shape[0], -1)
        w = f + self(f, torch.zeros(len(f), device=f.device, dtype=f.dtype))
        return (w**2).sum(1)

    def checkpoint(self) -> dict:
        return {"format": FORMAT, "spec": asdict(self.spec), "state_dict": self.state_dict()}

    @classmethod
    def from_checkpoint(cls, ckpt: dict) -> "FlowDensity":
        if ckpt.get("format") != FORMAT:
            raise ValueError(f"not a {FORMAT} checkpoint")
        m = cls(DensitySpec(**ckpt["spec"]))
        m.load_state_dict(ckpt["state_dict"])
        return m.eval()


def fit_density(latents: torch.Tensor, steps: int, seed: int, batch: int = 512, lr: float = 1e-3) -> FlowDensity:
    """Train the surrogate on ``latents (N, ...)`` (training frames' latents)."""
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    x = latents.reshape(len(latents), -1).float()
    model = FlowDensity(DensitySpec(dim=x.shape[1]))
    opt = torch.optim.Adam(model.parameters(), lr=lr)

    def step_fn(step: int):
        z = x[torch.randint(len(x), (batch,), generator=g)]
        w = torch.randn(z.shape, generator=g)
        tau = torch.rand(batch, generator=g)
        zt = z + tau[:, None] * (w - z)
        return ((model(zt, tau) - (w - z)) ** 2).mean(), None

    Loop(opt, steps, lr, desc="latent density surrogate", schedule=None,
         scheduler=torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(1, steps))).run(step_fn)
    return model.eval()
