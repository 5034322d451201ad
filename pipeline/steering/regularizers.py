"""Plausibility regularisers: statistics that keep the noise in the Gaussian typical set.

Paper Sec. 4.2 and Appendix C.2. For one window's noise ``eps`` of dimension ``D``
(any shape; batched over the first axis):

- ``C_norm = -(||eps|| - sqrt(D))^2`` (norm concentration);
- ``C_iso = -(1/k) ||Sigma_hat - I_k||_F^2`` with ``Sigma_hat = (1/m) sum_i eps_i eps_i^T``
  over the ``m = D // k`` blocks of a random permutation of the entries, averaged over
  ``P`` permutations (isotropy). Under N(0, I), ``E|C_iso| = (k + 1) / m``. When ``k``
  does not divide ``D`` each permutation drops its last ``D - m k`` entries;
- ``C_spec = -(1/B) sum_b (p_b - p_bar)^2`` over ``B`` radial spatial-frequency bins of
  the power ``|F(eps)|^2`` of the unitary 2-D DFT of every spatial slice (the last two
  axes), each bin's power averaged over its frequencies and all slices (spectral
  whiteness). Under N(0, I) every ``p_b`` has mean 1.

All are values to *maximise* (``<= 0``, 0 is perfectly typical). The released code's
variant (``spectral="every_bin"``) penalises every DFT frequency's slice-averaged power
against 1 instead of binned powers, plus an optional temporal-flatness term on the
per-frame energy (axis 1 of a ``(B, T, C, h, w)`` noise).
"""

from __future__ import annotations

import math

import torch


def flat(eps: torch.Tensor) -> torch.Tensor:
    return eps.reshape(eps.shape[0], -1)


def c_norm(eps: torch.Tensor) -> torch.Tensor:
    """``(B, ...) -> (B,)``: ``-(||eps|| - sqrt(D))^2``."""
    e = flat(eps)
    return -(e.norm(dim=1) - math.sqrt(e.shape[1])) ** 2


def chi2_logpdf_of_norm(eps: torch.Tensor) -> torch.Tensor:
    """``(B, ...) -> (B,)``: log density of ``||eps||^2`` under chi-square with D degrees of freedom."""
    e = flat(eps).double()
    D = e.shape[1]
    x = (e**2).sum(1).clamp_min(1e-300)
    k = D / 2.0
    return ((k - 1) * x.log() - x / 2 - k * math.log(2.0) - math.lgamma(k)).to(eps.dtype)


class Isotropy:
    """Blockwise isotropy over ``permutations`` random permutations of ``D`` entries.

    The permutations are drawn once from ``seed`` (the objective is the same function at
    every iteration). Two families:

    - ``uniform``: uniformly random permutations, stored (as int64 when that takes at most
      ``max_bytes``, else as int32, cast chunk by chunk; when even int32 does not fit, each
      chunk is redrawn from its own seed on every call);
    - ``affine``: ``i -> base[(a_p i + b_p) mod D]`` with one uniformly random ``base``
      permutation and random ``a_p`` coprime to ``D``, ``b_p``: every block is still a
      uniformly random k-subset, and the indices cost O(D) to rebuild on the device, so
      nothing of size ``P x D`` is ever stored (large noises: Vista's has 921,600 entries).

    ``auto`` takes ``uniform`` when it can be stored, else ``affine``. Within a chunk of
    permutations everything is one batched gather and one batched matrix product (no
    Python loop over permutations); the gradient is computed in closed form alongside the
    value, one chunk of blocks at a time.
    """

    def __init__(self, D: int, k: int, permutations: int, seed: int = 0, chunk: int | None = None,
                 max_bytes: int = 512 * 2**20, family: str = "auto", device: torch.device | str | None = None):
        if k < 1 or k > D:
            raise ValueError(f"isotropy block size k={k} must be in [1, D={D}]")
        if permutations < 1:
            raise ValueError(f"isotropy needs at least one permutation, got {permutations}")
        if family not in ("auto", "uniform", "affine"):
            raise ValueError(f"isotropy permutation family must be auto, uniform or affine, got {family!r}")
        self.D, self.k, self.P, self.m = int(D), int(k), int(permutations), int(D) // int(k)
        self.seed = int(seed)
        # about 64 MB of gathered float32 values per chunk
        self.chunk = int(chunk or max(1, min(self.P, (16 * 2**20) // max(1, self.D))))
        fits = self.P * self.D * 4 <= max_bytes
        self.index_dtype = torch.int64 if self.P * self.D * 8 <= max_bytes else torch.int32  # int64: no per-call cast
        self.family = ("uniform" if fits else "affine") if family == "auto" else family
        self.stored: torch.Tensor | None = None
        if self.family == "uniform" and fits:
            self.stored = torch.cat([self._draw(c) for c in range(self._chunks())]).to(device)
        if self.family == "affine":
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + 7)
            self.base = torch.randperm(self.D, generator=g)
            a, b = [], []
            while len(a) < self.P:
                x = int(torch.randint(1, max(2, self.D), (1,), generator=g))
                if math.gcd(x, self.D) == 1:
                    a.append(x)
                    b.append(int(torch.randint(0, self.D, (1,), generator=g)))
            self.a, self.b = torch.tensor(a), torch.tensor(b)

    def _chunks(self) -> int:
        return -(-self.P // self.chunk)

    def _draw(self, c: int) -> torch.Tensor:
        n = min(self.chunk, self.P - c * self.chunk)
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + c)
        idx = torch.argsort(torch.rand(n, self.D, generator=g), dim=1)[:, : self.m * self.k]
        return idx.to(self.index_dtype)

    def _perms(self, c: int, device) -> torch.Tensor:
        """``(p, m k)`` int64 indices of chunk ``c`` (``affine``: into the base-permuted noise)."""
        if self.family == "affine":  # positions in the base-permuted noise (see _value_and_grad)
            sl = slice(c * self.chunk, (c + 1) * self.chunk)
            a, b = self.a[sl].to(device), self.b[sl].to(device)
            if torch.device(device).type == "cpu" and self.D * self.D < 2**53:
                # exact in float64, and much faster than int64 division on a CPU
                i = torch.arange(self.m * self.k, device=device, dtype=torch.float64)
                x = torch.addcmul(b.double()[:, None], a.double()[:, None], i[None])
                return torch.remainder(x, self.D).long()
            i = torch.arange(self.m * self.k, device=device)
            return (a[:, None] * i[None] + b[:, None]) % self.D
        if self.stored is not None:
            if self.stored.device != torch.device(device):
                self.stored = self.stored.to(device)  # moved once, kept there
            return self.stored[c * self.chunk:(c + 1) * self.chunk].long()
        return self._draw(c).to(device).long()

    def indices(self, c: int, device) -> torch.Tensor:
        """``(p, m k)`` indices into the noise of chunk ``c``'s permutations (the definition)."""
        idx = self._perms(c, device)
        return self.base.to(idx.device)[idx] if self.family == "affine" else idx

    def _value_and_grad(self, e: torch.Tensor, need_grad: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``sum_p ||Sigma_p - I||_F^2`` per sample and its gradient, chunk by chunk.

        With ``X`` the ``(m, k)`` blocks of one permutation and ``S = X^T X / m``, the
        gradient of ``||S - I||_F^2`` w.r.t. ``X`` is ``(4 / m) X (S - I)``; it is scattered
        back to the noise's entries. Computing it here (instead of by autograd) holds one
        chunk of blocks at a time and costs two batched matrix products per chunk.
        """
        B = e.shape[0]
        eye = torch.eye(self.k, device=e.device, dtype=e.dtype)
        total = e.new_zeros(B)
        if self.family == "affine":  # e[base[pos]] = (e[base])[pos]: one gather of the base per call
            if self.base.device != e.device:
                self.base = self.base.to(e.device)
            e = e[:, self.base]
        grad = torch.zeros_like(e) if need_grad else None
        for c in range(self._chunks()):
            idx = self._perms(c, e.device)
            p = idx.shape[0]
            blocks = e[:, idx].view(B * p, self.m, self.k)
            diff = torch.bmm(blocks.transpose(1, 2), blocks) / self.m - eye
            total = total + (diff**2).sum(dim=(-1, -2)).view(B, p).sum(1)
            if need_grad:  # the scale on the small (k, k) factor, not on the blocks
                g = torch.bmm(blocks, diff * (4.0 / self.m))
                grad.index_add_(1, idx.reshape(-1), g.view(B, p * self.m * self.k))
        if need_grad and self.family == "affine":  # back from the base order
            grad = torch.empty_like(grad).index_copy_(1, self.base, grad)
        return total, grad

    def __call__(self, eps: torch.Tensor) -> torch.Tensor:
        """``(B, ...) -> (B,)``: ``C_iso`` averaged over the permutations (differentiable)."""
        e = flat(eps)
        if e.shape[1] != self.D:
            raise ValueError(f"isotropy built for D={self.D}, got noise of dimension {e.shape[1]}")
        return _IsotropyFn.apply(e, self).view(e.shape[0])

    def expected_abs(self) -> float:
        """``E|C_iso|`` under N(0, I): ``(k + 1) / m``."""
        return (self.k + 1) / self.m


class _IsotropyFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, e: torch.Tensor, iso: Isotropy) -> torch.Tensor:
        total, grad = iso._value_and_grad(e.detach(), e.requires_grad)
        scale = -1.0 / (iso.P * iso.k)
        ctx.save_for_backward(grad * scale if grad is not None else None)
        return total * scale

    @staticmethod
    def backward(ctx, g_out: torch.Tensor):
        (grad,) = ctx.saved_tensors
        return g_out[:, None] * grad, None


def radial_bins(h: int, w: int, bins: int) -> torch.Tensor:
    """``(h, w)`` int64 bin of every 2-D DFT frequency by its radius (``bins`` equal-width rings).

    Frequencies are in cycles per sample (``fftfreq``); the radius is normalised so that
    the corner frequency ``(1/2, 1/2)`` is 1. Empty rings are merged away by the caller.
    """
    fy = torch.fft.fftfreq(h)[:, None]
    fx = torch.fft.fftfreq(w)[None, :]
    r = torch.sqrt(fy**2 + fx**2) / math.sqrt(0.5)
    return torch.clamp((r * bins).long(), max=bins - 1)


class Spectral:
    """Spectral whiteness of the spatial slices (last two axes) of a noise.

    Args:
        shape: one window's noise shape, ``(..., h, w)``.
        bins: number of radial frequency bins ``B`` (empty rings are dropped).
        mode: ``binned`` (the paper's) or ``every_bin`` (the released code's).
        temporal: weight of the temporal-flatness term (``every_bin`` preset; needs a
            frame axis, the first axis of ``shape``).
    """

    def __init__(self, shape: tuple[int, ...], bins: int = 4, mode: str = "binned", temporal: float = 0.0):
        if len(shape) < 2:
            raise ValueError(f"spectral whiteness needs a noise with two spatial axes, got shape {shape}")
        if mode not in ("binned", "every_bin"):
            raise ValueError(f"spectral mode must be 'binned' or 'every_bin', got {mode!r}")
        self.shape, self.mode, self.temporal = tuple(shape), mode, float(temporal)
        h, w = shape[-2:]
        b = radial_bins(h, w, bins).flatten()
        used = torch.unique(b)
        remap = torch.full((int(b.max()) + 1,), -1, dtype=torch.long)
        remap[used] = torch.arange(len(used))
        self.bin_of = remap[b]  # (h w,) in [0, B')
        self.B = int(len(used))
        self.counts = torch.bincount(self.bin_of, minlength=self.B).float()
        self.n_min = int(self.counts.min()) * int(math.prod(shape[:-2]))

    def power(self, eps: torch.Tensor) -> torch.Tensor:
        """``(B, ..., h, w) -> (B, S, h*w)``: power of the unitary 2-D DFT of each slice."""
        x = eps.reshape(eps.shape[0], -1, *self.shape[-2:])
        f = torch.fft.fft2(x, norm="ortho")
        return (f.real**2 + f.imag**2).flatten(2)

    def binned(self, eps: torch.Tensor) -> torch.Tensor:
        """``(B, B_bins)``: the bin-averaged powers ``p_b``."""
        pw = self.power(eps).mean(1)  # (B, hw): averaged over slices
        idx = self.bin_of.to(pw.device)
        sums = pw.new_zeros(pw.shape[0], self.B).index_add_(1, idx, pw)
        return sums / self.counts.to(pw.device, pw.dtype)

    def __call__(self, eps: torch.Tensor) -> torch.Tensor:
        """``(B, ...) -> (B,)``: ``C_spec`` (<= 0)."""
        if self.mode == "binned":
            p = self.binned(eps)
            return -((p - p.mean(1, keepdim=True)) ** 2).mean(1)
        pw = self.power(eps).mean(1)
        value = -((pw - 1.0) ** 2).mean(1)
        if self.temporal and len(self.shape) >= 3:
            per_frame = (eps.reshape(eps.shape[0], self.shape[0], -1) ** 2).mean(2)  # (B, T)
            value = value - self.temporal * ((per_frame - per_frame.mean(1, keepdim=True)) ** 2).mean(1)
        return value


class Plausibility:
    """``C_pla = l1 C_norm + l2 C_iso + l3 C_spec`` for one window's noise shape."""

    def __init__(self, shape: tuple[int, ...], lambda_norm: float, lambda_iso: float, lambda_spec: float,
                 iso_block: int, iso_permutations: int, spec_bins: int = 4, spectral: str = "binned",
                 temporal: float = 0.0, seed: int = 0):
        self.shape = tuple(int(s) for s in shape)
        self.D = int(math.prod(self.shape))
        self.l1, self.l2, self.l3 = float(lambda_norm), float(lambda_iso), float(lambda_spec)
        self.iso = Isotropy(self.D, min(int(iso_block), self.D), int(iso_permutations), seed=seed)
        self.spec = Spectral(self.shape, spec_bins, spectral, temporal)

    def terms(self, eps: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"norm": c_norm(eps), "iso": self.iso(eps), "spec": self.spec(eps)}

    def __call__(self, eps: torch.Tensor) -> torch.Tensor:
        """``(B, *shape) -> (B,)``: the weighted sum (only the terms with non-zero weight are computed)."""
        value = eps.new_zeros(eps.shape[0])
        if self.l1:
            value = value + self.l1 * c_norm(eps)
        if self.l2:
            value = value + self.l2 * self.iso(eps)
        if self.l3:
            value = value + self.l3 * self.spec(eps)
        return value

    @torch.no_grad()
    def typicality(self, eps: torch.Tensor) -> dict[str, torch.Tensor]:
        """Every term whatever its weight, ``(B,)`` each: chi-square log-density of ``||eps||^2``, ``|C_norm|``, ``|C_iso|``, ``|C_spec|``."""
        t = self.terms(eps)
        return {"norm_logprob": chi2_logpdf_of_norm(eps), "norm": -t["norm"], "isotropy": -t["iso"],
                "spectral": -t["spec"]}
