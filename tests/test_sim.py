"""The naughty Dubins simulator: dynamics, flips, Monte Carlo ground truth, demonstrators, rendering, gym."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from pipeline.sim.demonstrator import expert_demos, random_trajectories
from pipeline.sim.dubins import (
    COLLISION,
    OUT_OF_BOUNDS,
    SUCCESS,
    DubinsParams,
    first_event,
    monte_carlo,
    rollout,
    safety_margin,
    sample_flips,
    step,
)
from pipeline.sim.render import render

P = DubinsParams()


def test_step_matches_paper_equation():
    rng = np.random.default_rng(0)
    s = rng.uniform(-1, 1, (64, 3))
    a = rng.uniform(-2, 2, 64)  # includes out-of-range actions: clipped to 1.25
    d = np.where(rng.random(64) < 0.5, -1.0, 1.0)
    nxt = step(s, a, d, P)
    ac = np.clip(a, -1.25, 1.25)
    expected = s + 0.05 * np.stack([np.cos(s[:, 2]), np.sin(s[:, 2]), d * ac], axis=1)
    np.testing.assert_allclose(nxt, expected, rtol=0, atol=1e-12)


def test_flip_frequency_matches_flip_prob():
    rng = np.random.default_rng(1)
    for p in (0.0, 0.2, 0.5):
        flips = sample_flips(rng, (200_000,), p)
        assert set(np.unique(flips)) <= {-1.0, 1.0}
        assert abs((flips < 0).mean() - p) < 4 * np.sqrt(p * (1 - p) / 200_000) + 1e-12


def test_flips_through_the_environment_match_flip_prob():
    env = gym.make("NaughtyDubins-v0", flip_prob=0.3)
    env.reset(seed=0, options={"state": [-1.0, 1.0, 0.0]})
    flips = []
    for _ in range(2000):
        _, _, term, trunc, info = env.step(np.array([0.0]))
        flips.append(info["flip"])
        if term or trunc:
            env.reset(options={"state": [-1.0, 1.0, 0.0]})
    assert abs(np.mean(np.array(flips) < 0) - 0.3) < 0.04


def test_safety_margin_and_events():
    s = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.25, 0.0, 0.0]])
    np.testing.assert_allclose(safety_margin(s, P), [-0.0625, 0.09 - 0.0625, 0.0])
    # straight toward the disc from the left: collision first
    states = rollout(np.array([[-1.0, 0.0, 0.0]]), np.zeros((1, 40)), np.ones((1, 40)), P)
    outcome, when = first_event(states, P, goal=True)
    assert outcome[0] == COLLISION and states[0, when[0], 0] >= -0.25
    states = rollout(np.array([[1.4, 1.0, 0.0]]), np.zeros((1, 10)), np.ones((1, 10)), P)
    assert first_event(states, P, goal=False)[0][0] == OUT_OF_BOUNDS
    states = rollout(np.array([[0.5, 1.0, 0.0]]), np.zeros((1, 20)), np.ones((1, 20)), P)
    assert first_event(states, P, goal=True)[0][0] == SUCCESS


def test_monte_carlo_straight_line_through_disc_always_fails():
    mc = monte_carlo(np.array([-1.0, 0.0, 0.0]), np.zeros(40), P, 2000, np.random.default_rng(0))
    assert mc["p_fail"] == 1.0 and mc["any_fail"] == 1.0 and mc["min_margin"] < 0


def test_monte_carlo_far_line_never_fails():
    mc = monte_carlo(np.array([-1.2, 1.0, 0.0]), np.zeros(40), P, 2000, np.random.default_rng(0))
    assert mc["p_fail"] == 0.0 and mc["any_fail"] == 0.0 and mc["min_margin"] > 0.5


def test_monte_carlo_flip_dependent_turn_is_strictly_between_and_stable():
    # heading +x below the disc, turning left (toward it): a flip-dependent near miss
    init, actions = np.array([-1.0, -0.45, 0.0]), np.full(40, 1.0)
    estimates = [monte_carlo(init, actions, P, 4000, np.random.default_rng(s))["p_fail"] for s in range(3)]
    assert all(0.05 < e < 0.95 for e in estimates), estimates
    se = np.sqrt(np.mean(estimates) * (1 - np.mean(estimates)) / 4000)
    assert max(estimates) - min(estimates) < 6 * se, estimates
    # without flips the same sequence is deterministic: exactly 0 or 1
    p0 = monte_carlo(init, actions, DubinsParams(flip_prob=0.0), 500, np.random.default_rng(0))["p_fail"]
    assert p0 in (0.0, 1.0)


def test_demonstrators_produce_successful_robust_and_risky_demos_that_differ():
    rng = np.random.default_rng(0)
    demos = expert_demos(12, 12, P, rng)
    assert [d.kind for d in demos].count("robust") == 12 and [d.kind for d in demos].count("risky") == 12
    for d in demos:  # every demo succeeded under its own flips
        outcome, when = first_event(d.states[None], P, goal=True)
        assert outcome[0] == SUCCESS and when[0] == len(d.actions)
    p = {k: np.mean([monte_carlo(d.states[0], d.actions, P, 1000, rng, goal=True)["p_fail"]
                     for d in demos if d.kind == k]) for k in ("robust", "risky")}
    assert p["risky"] > p["robust"] + 0.12, p
    risky_clearance = np.mean([np.sqrt(safety_margin(d.states, P) + P.disc_radius**2).min()
                               for d in demos if d.kind == "risky"])
    robust_clearance = np.mean([np.sqrt(safety_margin(d.states, P) + P.disc_radius**2).min()
                                for d in demos if d.kind == "robust"])
    assert risky_clearance < P.disc_radius + 0.15 < robust_clearance


def test_the_risky_clearance_moves_the_risky_line_and_its_default_is_the_old_design():
    from pipeline.sim.demonstrator import RISKY_CLEARANCE, _sample_knobs

    # the default draws the knobs exactly as the fixed 5-10 cm design did (same values, same stream)
    assert RISKY_CLEARANCE == 0.05
    knobs = _sample_knobs("risky", np.random.default_rng(3), 16, P)
    old = np.random.default_rng(3)
    turn_x = -(P.disc_radius + old.uniform(0.7, 0.85, 16))
    line_y = -(P.disc_radius + old.uniform(0.05, 0.10, 16))
    assert (knobs["turn_x"] == turn_x).all() and (knobs["line_y"] == line_y).all()
    default = expert_demos(0, 12, P, np.random.default_rng(3))
    below = np.array([-d.params["line_y"] - P.disc_radius for d in default])
    assert ((below >= 0.05) & (below <= 0.10)).all(), below
    near = expert_demos(0, 12, P, np.random.default_rng(3), risky_clearance=0.0)
    below_near = np.array([-d.params["line_y"] - P.disc_radius for d in near])
    assert ((below_near >= 0.0) & (below_near <= 0.05)).all(), below_near
    for d in near:  # still successes under their own flips
        assert first_event(d.states[None], P, goal=True)[0][0] == SUCCESS
    rng = np.random.default_rng(4)
    p = [np.mean([monte_carlo(d.states[0], d.actions, P, 1000, rng, goal=True)["p_collision"] for d in ds])
         for ds in (default, near)]
    assert p[1] > p[0], p  # the nearer line makes the near-misses riskier


def test_the_replay_screen_keeps_only_robust_demos_that_rarely_enter_the_disc():
    from pipeline.sim.demonstrator import replay_screen

    tried = []

    def counted(d):
        tried.append(screen(d))
        return tried[-1]

    screen = replay_screen(0.02, 200, P, np.random.default_rng(5))
    demos = expert_demos(6, 2, P, np.random.default_rng(0), keep={"robust": counted})
    robust = [d for d in demos if d.kind == "robust"]
    assert len(robust) == 6 and len(tried) > 6 and sum(tried) == 6  # some successful demos were screened out
    rng = np.random.default_rng(1)
    kept = [monte_carlo(d.states[0], d.actions, P, 2000, rng, goal=True)["p_collision"] for d in robust]
    unscreened = [monte_carlo(d.states[0], d.actions, P, 2000, rng, goal=True)["p_collision"]
                  for d in expert_demos(6, 0, P, np.random.default_rng(0))]
    assert max(kept) <= 0.06 and np.mean(kept) < np.mean(unscreened), (kept, unscreened)
    with pytest.raises(RuntimeError, match="pass its screen"):
        expert_demos(1, 0, P, np.random.default_rng(0), keep={"robust": lambda d: False})


def test_random_trajectories_contain_successes_and_failures_and_stay_in_bounds():
    trajs = random_trajectories(200, 50, P, np.random.default_rng(0))
    hits = [bool((safety_margin(t.states, P) <= 0).any()) for t in trajs]
    assert 0.1 < np.mean(hits) < 0.9
    assert all((np.abs(t.states[:, :2]) <= P.bound).all() for t in trajs)


def test_exit_frames_keep_the_steps_past_the_edge_and_the_same_draws():
    """``exit_frames``: a trajectory that leaves the arena keeps that many steps past its last
    state inside (the same draws, so the same trajectory up to there); one that stays inside is
    unchanged."""
    cut = random_trajectories(200, 50, P, np.random.default_rng(3))
    kept = random_trajectories(200, 50, P, np.random.default_rng(3), exit_frames=5)
    left = 0
    for a, b in zip(cut, kept):
        n = len(a.actions)
        assert np.array_equal(a.states, b.states[:n + 1]) and np.array_equal(a.actions, b.actions[:n])
        outside = (np.abs(b.states[:, :2]) > P.bound).any(axis=1)
        if outside.any():
            left += 1
            assert not outside[:n + 1].any() and outside[n + 1]  # cut at the last state inside ...
            assert len(b.actions) == min(50, n + 5)  # ... kept 5 steps past it (within the horizon)
        else:
            assert len(b.actions) == n
    assert left > 20


@pytest.mark.parametrize("size", [32, 64])
def test_render_shows_car_disc_and_heading(size):
    imgs = render(np.array([[-1.0, 1.0, 0.0], [-1.0, 1.0, np.pi]]), P, size)
    assert imgs.shape == (2, size, size, 3) and imgs.dtype == np.uint8
    c = size // 2
    assert imgs[0, c, c, 0] > 150 and imgs[0, c, c, 1] < 100  # red disc at the centre
    assert not np.array_equal(imgs[0], imgs[1])  # the heading is visible
    blue = imgs[0, ..., 2].astype(int) > imgs[0, ..., 0].astype(int) + 60
    ys, xs = np.nonzero(blue)
    # car at (-1, 1): upper-left quadrant
    assert xs.mean() < c and ys.mean() < c
    # the yellow nose sits ahead of the blue body: to the right at heading 0, to the left at pi
    for img, sign in ((imgs[0], 1), (imgs[1], -1)):
        rgb = img.astype(int)
        yellow = (rgb[..., 0] > 180) & (rgb[..., 1] > 140) & (rgb[..., 2] < 120)
        body = rgb[..., 2] > rgb[..., 0] + 60
        assert yellow.any()
        assert sign * (np.nonzero(yellow)[1].mean() - np.nonzero(body)[1].mean()) > 0


def test_gym_goal_env_episode():
    env = gym.make("NaughtyDubinsGoal-v0", flip_prob=0.0)
    obs, info = env.reset(seed=0)
    assert obs["image"].shape == (64, 64, 3) and obs["state"].shape == (3,)
    obs, _, _, _, _ = env.step(np.array([0.0]))
    # straight ahead from x ~ -1.4, y ~ 0 hits the disc before the goal
    events = []
    for _ in range(100):
        obs, r, term, trunc, info = env.step(np.array([0.0]))
        if term or trunc:
            events.append(info["event"])
            break
    assert events and events[0] in ("collision", "success")


def test_batch_env_matches_open_loop_rollout_and_event_classification():
    from pipeline.sim.env import BatchDubins

    rng = np.random.default_rng(3)
    B, T = 64, 100
    init = np.stack([rng.uniform(-1.4, -1.0, B), rng.uniform(-0.6, 0.6, B), rng.uniform(-0.5, 0.5, B)], 1)
    actions = rng.uniform(-1.25, 1.25, (B, T))
    flips = sample_flips(rng, (B, T), 0.2)
    env = BatchDubins(P, goal=True, image_size=16)
    obs = env.reset(init)
    assert obs["image"].shape == (B, 16, 16, 3)
    for t in range(T):
        env.step(actions[:, t], flips[:, t])
    states = rollout(init, actions, flips, P)
    outcome, when = first_event(states, P, goal=True)
    np.testing.assert_array_equal(env.outcome, outcome)
    np.testing.assert_array_equal(env.steps, np.minimum(when, T))
    # a finished car stays where its episode ended
    idx = np.arange(B)
    np.testing.assert_allclose(env.states, states[idx, np.minimum(when, T)])


def test_task_starts_put_world_model_data_where_the_demos_begin():
    from pipeline.sim.demonstrator import sample_start

    plain = random_trajectories(300, 20, P, np.random.default_rng(1))
    mixed = random_trajectories(300, 20, P, np.random.default_rng(1), task_starts=0.3)
    lo, hi = sample_start(np.random.default_rng(0), 1000).min(0), sample_start(np.random.default_rng(0), 1000).max(0)

    def at_task_start(trajs):
        s = np.array([t.states[0] for t in trajs])
        return ((s >= lo - 1e-9) & (s <= hi + 1e-9)).all(axis=1)

    assert at_task_start(plain).sum() == 0  # uniform starts never begin at the left edge heading +x
    assert 0.2 < at_task_start(mixed).mean() < 0.4
    # task_starts=0 keeps the random streams (the detection pairs do not change)
    again = random_trajectories(300, 20, P, np.random.default_rng(1), task_starts=0.0)
    assert all(np.array_equal(a.states, b.states) for a, b in zip(plain, again))


def test_saturated_share_holds_full_turns_and_zero_keeps_the_streams():
    plain = random_trajectories(200, 30, P, np.random.default_rng(2))
    again = random_trajectories(200, 30, P, np.random.default_rng(2), saturated=0.0)
    assert all(np.array_equal(a.actions, b.actions) for a, b in zip(plain, again))
    full = np.concatenate([t.actions for t in random_trajectories(200, 30, P, np.random.default_rng(2), saturated=1.0)])
    assert np.array_equal(np.abs(full), np.full_like(full, P.max_omega))
    assert 0.4 < (full > 0).mean() < 0.6  # both signs
    half = np.concatenate([t.actions for t in random_trajectories(200, 30, P, np.random.default_rng(2), saturated=0.5)])
    share = (np.abs(half) == P.max_omega).mean()  # per step, so weighted by the hold lengths
    assert 0.4 < share < 0.6


def test_render_torch_is_the_renderer_and_the_fit_reads_states_back_from_frames():
    """The metrics' instrument: the torch renderer matches ``render`` to rounding, and fitting it
    to recorded frames (rendered at 64, area-averaged to 32 as the datasets are) recovers the
    states far below a pixel (9.4 cm); a frame without the car reads far outside the arena."""
    import torch

    from pipeline.data.frames import downsample
    from pipeline.sim.fit import ABSENT, fit_states, render_torch

    p = DubinsParams()
    rng = np.random.default_rng(3)
    states = np.concatenate([rng.uniform(-1.3, 1.3, (64, 2)), rng.uniform(-np.pi, np.pi, (64, 1))], axis=1)
    ref = render(states, p, 64).astype(np.float64)
    mine = render_torch(torch.from_numpy(states), p, 64).permute(0, 2, 3, 1).numpy() * 255
    assert np.abs(mine - ref).max() <= 0.5 + 1e-6
    frames = torch.from_numpy(downsample(render(states, p, 64), 32)).permute(0, 3, 1, 2).float() / 255
    fit, residual = fit_states(frames, p, 64)
    pos = np.linalg.norm(fit[:, :2].numpy() - states[:, :2], axis=1)
    dth = np.abs(np.angle(np.exp(1j * (fit[:, 2].numpy() - states[:, 2]))))
    assert np.median(pos) < 1e-3 and pos.max() < 5e-3, pos.max()
    assert np.median(dth) < 5e-3 and dth.max() < 5e-2, dth.max()
    assert residual.max() < 2e-3
    # fitting only the frames near the disc: those are fitted as before, the others keep a rough
    # reading that is still far from the disc
    part, res = fit_states(frames, p, 64, only_within=0.6)
    near = torch.from_numpy(np.linalg.norm(states[:, :2], axis=1) < 0.5)
    assert torch.allclose(part[near], fit[near], atol=1e-4) and near.any()
    far_ = torch.from_numpy(np.linalg.norm(states[:, :2], axis=1) > 0.7)
    assert (part[far_, :2].norm(dim=1) > 0.55).all() and res[far_].isnan().all()
    # a worse start converges to the same states; a carless frame reads as absent
    fit2, _ = fit_states(frames, p, 64, init=torch.from_numpy(states).float() + torch.tensor([0.03, -0.03, 0.2]))
    assert np.linalg.norm(fit2[:, :2].numpy() - states[:, :2], axis=1).max() < 5e-3
    gone = torch.from_numpy(downsample(render(np.array([[2.0, 0.0, 0.0], [0.0, -1.9, 1.0]]), p, 64), 32))
    far, _ = fit_states(gone.permute(0, 3, 1, 2).float() / 255, p, 64)
    assert (far[:, :2] == ABSENT * p.bound).all()


def _brute_force_min_margin(init, actions, p):
    """The lowest safety margin over every flip sequence, the start included (``monte_carlo``'s
    ``min_margin``: a rollout ends at its first entry into the disc or exit from the bounds, that
    step included)."""
    import itertools

    from pipeline.sim.dubins import out_of_bounds, rollout, safety_margin

    flips = np.array(list(itertools.product([1.0, -1.0], repeat=len(actions))))
    s = rollout(np.repeat(init[None], len(flips), 0), np.repeat(actions[None], len(flips), 0), flips, p)[:, 1:]
    m = safety_margin(s, p)
    ended = (m <= 0) | out_of_bounds(s, p)
    last = np.where(ended.any(1), ended.argmax(1), len(actions) - 1)
    after = float(np.where(np.arange(len(actions))[None] <= last[:, None], m, np.inf).min())
    return min(after, float(safety_margin(init[None], p)[0]))


def test_worst_case_flips_equal_the_brute_force_minimum_on_short_pairs():
    from pipeline.sim.demonstrator import random_trajectories
    from pipeline.sim.reach import worst_case

    p = DubinsParams()
    pairs = random_trajectories(40, 12, p, np.random.default_rng(3))
    seen = {False: 0, True: 0}
    for d in pairs:
        exact = _brute_force_min_margin(d.states[0], d.actions, p)
        r = worst_case(d.states[0], d.actions, p)  # the default cells and beam
        assert r.fails == (exact <= 0)
        if not r.fails:  # a safe pair: its branch is a real rollout (>= the minimum), its cells merge near states
            assert exact - 1e-12 <= r.margin <= exact + 1e-4
            fine = worst_case(d.states[0], d.actions, p, cell=(1e-9, 1e-9, 1e-9), beam=10**6)  # no merging
            assert fine.margin == pytest.approx(exact, abs=1e-12)
        seen[r.fails] += 1
    assert min(seen.values()) >= 3  # both kinds among the pairs


def test_worst_case_finds_a_failure_monte_carlo_misses_and_its_flips_reproduce_it():
    from pipeline.sim.dubins import COLLISION, first_event, rollout
    from pipeline.sim.reach import worst_case

    p = DubinsParams()
    # heading +x above the disc, turning left (away from it): only about 13 flips in 18 steps
    # (probability about 1e-6) turn the car into the disc
    init, actions = np.array([-1.0, 0.5, 0.0]), np.full(40, 1.25)
    mc = monte_carlo(init, actions, p, 2000, np.random.default_rng(0))
    assert mc["any_fail"] == 0.0 and mc["min_margin"] > 0.1
    r = worst_case(init, actions, p)
    assert r.fails and 10 <= int((r.flips < 0).sum()) <= 20
    outcome, when = first_event(rollout(init[None], actions[None], r.flips[None], p), p, goal=False)
    assert outcome[0] == COLLISION and when[0] == r.step
