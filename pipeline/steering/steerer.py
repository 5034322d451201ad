"""Steering a world model's imagination by its initial noise (paper Algorithm 1) and the baselines.

One interface for every method: :func:`steer` takes a batch of episodes (first latent
frame, actions, lengths, per-episode seeds) and returns a :class:`SteerResult` with the
worst-case imagination, the critic score per iteration, the nominal score, the
typicality statistics of the returned noise and the seeds.

Methods (``SteerSettings.method``):

- ``nominal``: one imagination from ``eps_0 ~ N(0, I)`` (the episode's seed).
- ``best_of_n``: ``n`` imaginations (``eps_0`` first), the one with the highest score;
  ``n`` defaults to ``iterations``, the number of generations StressDream uses.
- ``stressdream``: gradient ascent on the noise of ``beta * dS/dx0 + grad C_pla`` (approximate
  gradient: score distillation) or of ``dS/deps + grad C_pla`` (exact: through the sampler,
  gradient-checkpointed per Euler step), per-dimension clamp, global-norm clip, no momentum,
  projection to the ``sqrt(D)`` shell when ``| ||eps|| - sqrt(D) | > shell_tolerance``,
  the best iteration kept. ``stressdream_noreg`` / ``_no_norm`` / ``_no_iso`` / ``_no_spec``
  drop all or one regulariser; dropping the norm term also drops the shell projection
  (both constrain the norm), as in the paper's ablation table.
- ``classifier_guidance``: the nominal noise, with the critic's gradient on the one-step
  clean estimate ``x0_hat`` added to ``x0_hat`` at every Euler step (paper Appendix D).

``sign``: ``pessimistic`` steers toward the failure (maximises the score), ``optimistic``
away from it. ``windows``: ``sequential`` optimises each window's noise in turn (the
paper's; a window is scored on its own frames and the best one conditions the next),
``joint`` optimises all windows' noises together on the whole trajectory's score.

Episodes of a batch may differ in length: each is padded by repeating its last action,
and frames past its end are replaced by its last frame before scoring, so the score is
that of the episode's own frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import torch

from pipeline.steering.methods import STEERERS
from pipeline.steering.options import SteerOptions
from pipeline.steering.regularizers import Plausibility
from pipeline.world_models.base import WorldModel, pad_actions, windows_needed

@dataclass
class SteerSettings(SteerOptions):
    """:class:`~pipeline.steering.options.SteerOptions` and the seed of the run; the settings
    that the method fixes (``STEERERS`` ``sets``: a variant's zero weights) replace the config's."""

    seed: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        for key, value in STEERERS.get(self.method).setting("sets").items():
            setattr(self, key, value)

    @property
    def direction(self) -> float:
        return 1.0 if self.sign == "pessimistic" else -1.0

    def lambdas(self) -> tuple[float, float, float]:
        return self.lambda_norm, self.lambda_iso, self.lambda_spec

    @property
    def projects(self) -> bool:
        return self.renormalize != "none"

    @property
    def generations(self) -> int:
        """Imaginations per episode (the cost): ``iterations`` for StressDream, ``n`` for best-of-N."""
        return STEERERS.get(self.method).setting("generations", self)


@dataclass
class Batch:
    """Episodes steered together.

    Args:
        first_latents: ``(B, T_h, ...)`` encoded observed history (first frame).
        actions: ``(B, T, A)`` raw actions, padded to the longest episode (with anything:
            an episode's actions past its length are replaced by its last action).
        lengths: ``(B,)`` number of actions (= imagined frames) of each episode.
        seeds: one seed per episode: its initial noise and best-of-N samples.
    """

    first_latents: torch.Tensor
    actions: torch.Tensor
    lengths: torch.Tensor
    seeds: list[int]


class Start(NamedTuple):
    """What every steering algorithm starts from: the batch, its first latents, the actions
    padded to ``K`` windows of ``H``, the lengths, the initial noise ``eps0`` and its nominal
    imagination and score; ``T`` imagined frames."""

    batch: Batch
    first: torch.Tensor
    acts: torch.Tensor
    lengths: torch.Tensor
    eps0: torch.Tensor
    nominal: torch.Tensor
    nominal_score: torch.Tensor
    T: int
    K: int


@dataclass
class SteerResult:
    latents: torch.Tensor  # (B, T, ...) worst-case imagination (best iteration)
    noise: torch.Tensor  # (B, K, *noise_shape) its noise
    nominal_latents: torch.Tensor  # (B, T, ...) the imagination of eps_0
    nominal_score: torch.Tensor  # (B,)
    best_score: torch.Tensor  # (B,) critic score of the worst-case imagination
    scores: torch.Tensor  # (B, iterations): score of each iteration (see Steerer docs)
    typicality: dict[str, torch.Tensor] = field(default_factory=dict)  # (B,) each
    seeds: list[int] = field(default_factory=list)
    windows: torch.Tensor | None = None  # (B,) windows each episode uses
    lengths: torch.Tensor | None = None  # (B,) imagined frames of each episode
    skipped: torch.Tensor | None = None  # (B,) iterations skipped for a NaN/inf gradient, noise or score


def initial_noise(seed: int, K: int, shape: tuple[int, ...], sample: int = 0) -> torch.Tensor:
    """``(K, *shape)`` N(0, I) noise of one episode; window k's values do not depend on K."""
    g = torch.Generator().manual_seed(int(seed) * 1009 + int(sample))
    return torch.stack([torch.randn(shape, generator=g) for _ in range(K)])


def clamp_to_length(video: torch.Tensor, lengths: torch.Tensor, offset: int = 0) -> torch.Tensor:
    """Replace frames ``t >= length`` (absolute frame index ``offset + t``) by the last valid frame."""
    T = video.shape[2]
    t = torch.arange(offset, offset + T, device=video.device)
    last = (lengths.to(video.device) - 1)[:, None]
    idx = torch.minimum(t[None], last) - offset
    idx = idx.clamp(0, T - 1)  # a window wholly past the end repeats its own first frame (masked anyway)
    gather = idx[:, None, :, None, None, None].expand(-1, video.shape[1], -1, *video.shape[3:])
    return torch.gather(video, 2, gather)


class Steerer:
    """Steers batches of episodes of one world model with one critic."""

    def __init__(self, model: WorldModel, critic, settings: SteerSettings, spec=None):
        self.model, self.critic, self.s, self.spec = model, critic, settings, spec
        self.noise_shape = tuple(model.noise_shape(None))
        l1, l2, l3 = settings.lambdas()
        self.pla = Plausibility(self.noise_shape, l1, l2, l3, settings.iso_block, settings.iso_permutations,
                                settings.spec_bins, settings.spectral, settings.temporal_flatness, seed=settings.seed)
        self.D = int(math.prod(self.noise_shape))
        self.skipped: torch.Tensor | None = None

    # --- generation ---------------------------------------------------------------------
    def _score(self, latents: torch.Tensor, lengths: torch.Tensor, offset: int = 0) -> torch.Tensor:
        video = clamp_to_length(self.model.decode(latents), lengths, offset)
        return self.critic.score(video, self.spec)

    def _window(self, eps: torch.Tensor, history: torch.Tensor, acts: torch.Tensor, mode: str):
        """One window. ``mode``: ``none`` (no graph), ``exact`` (graph through the sampler from
        ``eps``), ``approx`` (sampler without graph; returns a leaf ``x0`` whose latents keep a
        graph to ``history``)."""
        m = self.model
        ctx = m.context(history, acts)
        steps = self.s.sampling_steps
        if mode == "exact":
            return m.to_latents(m.sample_x0(eps, ctx, steps, checkpoint_steps=True), ctx), None
        with torch.no_grad():
            ctx_ng = m.context(history.detach(), acts)
            x0 = m.sample_x0(eps.detach(), ctx_ng, steps)
        if mode == "none":
            with torch.no_grad():
                return m.to_latents(x0, ctx_ng), None
        x0 = x0.requires_grad_(True)
        return m.to_latents(x0, ctx), x0

    def imagine(self, first: torch.Tensor, acts: torch.Tensor, noise: torch.Tensor, mode: str = "none"):
        """All windows; returns latents ``(B, K H, ...)`` and the per-window leaves of ``approx``."""
        H = self.model.window
        history, out, leaves = first, [], []
        for k in range(noise.shape[1]):
            lat, x0 = self._window(noise[:, k], history, acts[:, k * H:(k + 1) * H], mode)
            out.append(lat)
            leaves.append(x0)
            history = self.model.next_history(history, lat, acts[:, k * H:(k + 1) * H])
        return torch.cat(out, dim=1), leaves

    # --- the update ---------------------------------------------------------------------
    def _clip_norm(self, g: torch.Tensor, max_norm: float | None) -> torch.Tensor:
        if max_norm is None:
            return g
        n = g.flatten(1).norm(dim=1).clamp_min(1e-12)
        return g * torch.clamp(max_norm / n, max=1.0).view(-1, *[1] * (g.dim() - 1))

    def _renorm(self, eps: torch.Tensor) -> torch.Tensor:
        """Per window (``eps (B, K, *shape)``): projection to the shell or z-score."""
        if not self.s.projects:
            return eps
        f = eps.flatten(2)
        if self.s.renormalize == "zscore":
            f = (f - f.mean(2, keepdim=True)) / f.std(2, keepdim=True).clamp_min(1e-8)
            return f.view_as(eps)
        n = f.norm(dim=2, keepdim=True)
        r = math.sqrt(self.D)
        far = (n - r).abs() > self.s.shell_tolerance
        return torch.where(far, f * (r / n.clamp_min(1e-12)), f).view_as(eps)

    def _update(self, eps: torch.Tensor, g_sem: torch.Tensor, active: torch.Tensor,
                fallback: torch.Tensor | None = None) -> torch.Tensor:
        """``eps, g_sem (B, K, *shape)`` -> the next noise (Algorithm 1 lines 6-14).

        An episode whose noise, semantic or regulariser gradient holds a NaN/inf skips the
        step (counted in ``self.skipped``): its noise stays (or, when the noise itself is not
        finite, returns to ``fallback``, its best noise so far)."""
        s = self.s
        B = eps.shape[0]
        eps_ok = torch.isfinite(eps.flatten(1)).all(1)
        safe = torch.where(eps_ok.view(-1, *[1] * (eps.dim() - 1)), eps, torch.zeros_like(eps))
        with torch.enable_grad():
            e = safe.detach().requires_grad_(True)
            flat_w = e.reshape(-1, *self.noise_shape)
            reg = self.pla(flat_w).sum()
            g_reg = torch.autograd.grad(reg, e)[0] if reg.requires_grad else torch.zeros_like(e)
        ok = eps_ok & torch.isfinite(g_sem.flatten(1)).all(1) & torch.isfinite(g_reg.flatten(1)).all(1)
        if not bool(ok.all()):
            self._count_skips(~ok & active.bool(), B)
            g_sem = torch.nan_to_num(g_sem, nan=0.0, posinf=0.0, neginf=0.0)
            g_reg = torch.nan_to_num(g_reg, nan=0.0, posinf=0.0, neginf=0.0)
        g = self._clip_norm(g_sem, s.clip_semantic) + self._clip_norm(g_reg, s.clip_regularizer)
        g = g.clamp(-s.clamp, s.clamp)
        g = self._clip_norm(g, s.clip)
        g = g * (active.bool() & ok).view(-1, *[1] * (g.dim() - 1)).to(g.dtype)
        new = self._renorm(safe + s.step_size * g).detach()
        if not bool(eps_ok.all()):
            back = fallback if fallback is not None else torch.zeros_like(eps)
            new = torch.where(eps_ok.view(-1, *[1] * (eps.dim() - 1)), new, back.to(new.dtype))
        return new

    def _count_skips(self, rows: torch.Tensor, B: int) -> None:
        if self.skipped is None or len(self.skipped) != B:
            self.skipped = torch.zeros(B, dtype=torch.long, device=rows.device)
        self.skipped += rows.long()

    @staticmethod
    def _finite_score(sc: torch.Tensor) -> torch.Tensor:
        """A NaN score never counts as the best (it is -inf for the comparison)."""
        return torch.where(torch.isfinite(sc), sc, torch.full_like(sc, -float("inf")))

    # --- methods ------------------------------------------------------------------------
    def __call__(self, batch: Batch) -> SteerResult:
        s, m = self.s, self.model
        H = m.window
        T = int(batch.actions.shape[1])
        K = windows_needed(T, H)
        lengths = batch.lengths.long()
        # every episode repeats its own last action past its end (what it would see alone)
        dev = batch.actions.device
        lengths = lengths.to(dev)
        t = torch.minimum(torch.arange(K * H, device=dev)[None], lengths[:, None] - 1)
        acts = torch.gather(pad_actions(batch.actions, K * H), 1,
                            t[..., None].expand(-1, -1, batch.actions.shape[2]))
        k_used = (lengths + H - 1) // H
        self.skipped = torch.zeros(len(batch.seeds), dtype=torch.long, device=dev)
        eps0 = torch.stack([initial_noise(sd, K, self.noise_shape) for sd in batch.seeds]).to(dev)
        first = batch.first_latents
        with torch.no_grad():
            nominal, _ = self.imagine(first, acts, eps0)
            nominal_score = self._score(nominal[:, :T], lengths)
        start = Start(batch, first, acts, lengths, eps0, nominal, nominal_score, T, K)
        res = STEERERS.get(s.method).load()(self, start)  # the method's algorithm
        res.seeds = list(batch.seeds)
        res.windows = k_used
        res.lengths = lengths
        res.typicality = self.typicality(res.noise, k_used)
        res.skipped = self.skipped.clone()
        return res

    def typicality(self, noise: torch.Tensor, k_used: torch.Tensor) -> dict[str, torch.Tensor]:
        """Per episode over its own windows: the minimum chi-square log-probability of the
        norm, and the mean ``|C_norm|``, ``|C_iso|``, ``|C_spec|``."""
        B, K = noise.shape[:2]
        t = self.pla.typicality(noise.reshape(B * K, *self.noise_shape))  # every term, whatever the weights
        valid = (torch.arange(K, device=noise.device)[None] < k_used[:, None].to(noise.device)).float()
        out = {}
        for term, v in t.items():
            v = v.view(B, K).float()
            if term == "norm_logprob":
                out[term] = torch.where(valid > 0, v, torch.full_like(v, float("inf"))).min(1).values
            else:
                out[term] = (v * valid).sum(1) / valid.sum(1).clamp_min(1)
        return out

    # --- the algorithms (registered in pipeline.steering.methods.STEERERS) ----------------
    def nominal(self, start: Start) -> SteerResult:
        """One imagination from ``eps_0``."""
        nominal, score = start.nominal[:, :start.T], start.nominal_score
        return SteerResult(nominal, start.eps0, nominal, score, score, score[:, None].clone())

    def stressdream(self, start: Start) -> SteerResult:
        """Algorithm 1, each window in turn (``windows=sequential``) or all together (``joint``)."""
        return self._joint(start) if self.s.windows == "joint" else self._sequential(start)

    def classifier_guidance(self, start: Start) -> SteerResult:
        return self._guidance(start)

    def best_of_n(self, start: Start) -> SteerResult:
        """``n`` imaginations (``eps_0`` first), the one with the highest score."""
        batch, first, acts, lengths, eps0, nominal, nominal_score, T, K = start
        n = self.s.generations
        best_lat, best_eps = nominal.clone(), eps0.clone()
        best = nominal_score * self.s.direction
        scores = [nominal_score]
        for j in range(1, n):
            eps = torch.stack([initial_noise(sd, K, self.noise_shape, sample=j) for sd in batch.seeds]).to(eps0.device)
            with torch.no_grad():
                lat, _ = self.imagine(first, acts, eps)
                sc = self._score(lat[:, :T], lengths)
            scores.append(sc)
            better = sc * self.s.direction > best
            best = torch.where(better, sc * self.s.direction, best)
            best_lat[better], best_eps[better] = lat[better], eps[better]
        return SteerResult(best_lat[:, :T], best_eps, nominal[:, :T], nominal_score, best * self.s.direction,
                           torch.stack(scores, 1))

    def _joint(self, start: Start) -> SteerResult:
        _, first, acts, lengths, eps0, nominal, nominal_score, T, _ = start
        s = self.s
        eps = eps0.clone()
        B = eps.shape[0]
        best = torch.full((B,), -float("inf"), device=eps.device)
        best_lat, best_eps = nominal.clone(), eps0.clone()
        scores = []
        active = torch.ones(B, dtype=torch.bool, device=eps.device)
        for _ in range(s.iterations):
            with torch.enable_grad():
                e = eps.clone().requires_grad_(s.gradient == "exact")
                lat, leaves = self.imagine(first, acts, e, mode=s.gradient)
                sc = self._score(lat[:, :T], lengths)
                obj = (sc * s.direction).sum()
                if s.gradient == "exact":
                    g_sem = torch.autograd.grad(obj, e)[0]
                else:
                    g_sem = s.beta * torch.stack(torch.autograd.grad(obj, leaves), 1)
            sc = sc.detach()
            scores.append(sc)
            better = self._finite_score(sc * s.direction) > best
            best = torch.where(better, sc * s.direction, best)
            best_lat[better], best_eps[better] = lat.detach()[better], eps[better]
            eps = self._update(eps, g_sem.detach(), active, fallback=best_eps)
        return SteerResult(best_lat[:, :T], best_eps, nominal[:, :T], nominal_score, best * s.direction,
                           torch.stack(scores, 1))

    def _sequential(self, start: Start) -> SteerResult:
        _, first, acts, lengths, eps0, nominal, nominal_score, T, _ = start
        s, m = self.s, self.model
        H = m.window
        B, K = eps0.shape[:2]
        history = first
        out_lat, out_eps = [], []
        per_iter = torch.full((B, s.iterations), -float("inf"), device=eps0.device)
        for k in range(K):
            active = lengths > k * H
            eps = eps0[:, k:k + 1].clone()
            a = acts[:, k * H:(k + 1) * H]
            best = torch.full((B,), -float("inf"), device=eps0.device)
            best_lat = best_eps = None
            for i in range(s.iterations):
                with torch.enable_grad():
                    e = eps.clone().requires_grad_(s.gradient == "exact")
                    lat, x0 = self._window(e[:, 0], history, a, s.gradient)
                    sc = self._score(lat, lengths, offset=k * H)
                    obj = (sc * s.direction).sum()
                    if s.gradient == "exact":
                        g_sem = torch.autograd.grad(obj, e)[0]
                    else:
                        g_sem = s.beta * torch.autograd.grad(obj, x0)[0][:, None]
                sc = sc.detach()
                lat = lat.detach()
                per_iter[:, i] = torch.where(active, torch.maximum(per_iter[:, i], sc * s.direction), per_iter[:, i])
                if best_lat is None:
                    best_lat, best_eps = lat.clone(), eps.clone()
                better = self._finite_score(sc * s.direction) > best
                best = torch.where(better, sc * s.direction, best)
                best_lat[better], best_eps[better] = lat[better], eps[better]
                if i < s.iterations - 1:
                    fallback = torch.where(torch.isfinite(best_eps.flatten(1)).all(1).view(-1, 1, *[1] * (eps.dim() - 2)),
                                           best_eps, eps0[:, k:k + 1])
                    eps = self._update(eps, g_sem.detach(), active, fallback=fallback)
            out_lat.append(best_lat)
            out_eps.append(best_eps)
            history = m.next_history(history, best_lat, a)
        lat, eps = torch.cat(out_lat, 1)[:, :T], torch.cat(out_eps, 1)
        with torch.no_grad():
            best_score = self._score(lat, lengths)
        if s.keep_nominal:  # the greedy windows ended below the nominal imagination: keep that
            worse = best_score * s.direction < nominal_score * s.direction
            lat[worse], eps[worse] = nominal[:, :T][worse], eps0[worse]
            best_score = torch.where(worse, nominal_score, best_score)
        return SteerResult(lat, eps, nominal[:, :T], nominal_score, best_score, per_iter * s.direction)

    def _guidance(self, start: Start) -> SteerResult:
        _, first, acts, lengths, eps0, nominal, nominal_score, T, _ = start
        s, m = self.s, self.model
        H = m.window
        history = first
        out = []
        sig = m.sigmas(s.sampling_steps).tolist()
        for k in range(eps0.shape[1]):
            ctx = m.context(history, acts[:, k * H:(k + 1) * H])
            active = (lengths > k * H).float().view(-1, *[1] * (eps0.dim() - 2))
            x = m.initial_x(eps0[:, k])
            first = None
            for a, b in zip(sig[:-1], sig[1:]):
                with torch.no_grad():
                    sa = torch.full((x.shape[0],), a, device=x.device)
                    x0 = m.denoise(x, sa, ctx)
                    first = x0 if first is None else first
                with torch.enable_grad():
                    x0g = x0.clone().requires_grad_(True)
                    sc = self._score(m.to_latents(x0g, ctx), lengths, offset=k * H)
                    g = torch.autograd.grad((sc * s.direction).sum(), x0g)[0]
                ok = torch.isfinite(g.flatten(1)).all(1)
                if not bool(ok.all()):  # skip this step's guidance for those episodes
                    self._count_skips(~ok & (active.flatten() > 0), g.shape[0])
                    g = torch.nan_to_num(g, nan=0.0, posinf=0.0, neginf=0.0) * ok.view(-1, *[1] * (g.dim() - 1))
                g = self._clip_norm(g.clamp(-s.clamp, s.clamp), s.clip) * active
                x0 = x0 + s.guidance_scale * g
                x = x + (b - a) * (x - x0) / a
            with torch.no_grad():
                lat = m.to_latents(m.finish_x0(x, first, s.sampling_steps), ctx)
            out.append(lat)
            history = m.next_history(history, lat, acts[:, k * H:(k + 1) * H])
        lat = torch.cat(out, 1)[:, :T]
        with torch.no_grad():
            sc = self._score(lat, lengths)
        return SteerResult(lat, eps0, nominal[:, :T], nominal_score, sc, sc[:, None].clone())
