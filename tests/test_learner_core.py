"""LearnerCore in one process: chunk validation, policy lag, bounded queue, learning, bitwise resume, wire format.

The synthetic task is a batched 1-D point mass reaching a random target (numpy, below): obs (x, g), privileged
critic obs (x, g, g - x, t/T), action = velocity command, 20-step episodes (time-out), a fall if |x| > 1.5.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from common import methods
from common.config import Config, PPOConfig, RewardConfig, config_to_dict
from common.env.symmetry import PolicyMirror, SignedPermutation
from common.rl.networks import ActorPolicy
from common.rl.ppo import NonFiniteError
from common.store import checkpoint as ck
from common.wire import messages as wire
from services.learner.core import ChunkError, LearnerCore

DO, DC, DA = 2, 4, 1


class PointMass:
    """E point masses; resets draw from numpy's global RNG (so a checkpoint's RNG state covers them)."""

    def __init__(self, num_envs: int, episode_steps: int = 20) -> None:
        self.E, self.T = num_envs, episode_steps
        self.x, self.g, self.t = np.zeros(num_envs), np.zeros(num_envs), np.zeros(num_envs, np.int64)
        self.reset(np.ones(num_envs, bool))

    def reset(self, mask: np.ndarray) -> None:
        n = int(mask.sum())
        self.x[mask] = np.random.uniform(-0.2, 0.2, n)  # noqa: NPY002
        self.g[mask] = np.random.uniform(-1.0, 1.0, n)  # noqa: NPY002
        self.t[mask] = 0

    def obs(self) -> np.ndarray:
        return np.stack([self.x, self.g], -1).astype(np.float32)  # [E, 2]

    def critic_obs(self) -> np.ndarray:
        return np.stack([self.x, self.g, self.g - self.x, self.t / self.T], -1).astype(np.float32)  # [E, 4]

    def step(self, a: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
        u = a[:, 0].astype(np.float64)
        self.x = self.x + 0.1 * np.clip(u, -1.0, 1.0)
        self.t += 1
        terms = {"task/track": -np.abs(self.x - self.g), "reg/action": -0.01 * u**2}
        fall = np.abs(self.x) > 1.5
        timeout = (self.t >= self.T) & ~fall
        return terms, fall | timeout, timeout

    def state(self) -> dict[str, torch.Tensor]:
        return {
            "x": torch.from_numpy(self.x.copy()),
            "g": torch.from_numpy(self.g.copy()),
            "t": torch.from_numpy(self.t.copy()),
        }

    def load(self, s: dict[str, torch.Tensor]) -> None:
        self.x, self.g, self.t = s["x"].numpy().copy(), s["g"].numpy().copy(), s["t"].numpy().copy()


def rollout(env: PointMass, pol: ActorPolicy, steps: int, adp: bool = False) -> dict[str, Any]:
    """One rollout_chunk body of ``steps`` steps (actions sampled from torch's global RNG)."""
    T, E = steps, env.E
    body: dict[str, Any] = {
        "actor_id": "a0",
        "seq": 0,
        "policy_version": pol.version,
        "policy_incarnation": pol.incarnation,
        "obs": np.zeros((T, E, DO), np.float32),
        "critic_obs": np.zeros((T, E, DC), np.float32),
        "actions": np.zeros((T, E, DA), np.float32),
        "log_probs": np.zeros((T, E), np.float32),
        "dones": np.zeros((T, E), bool),
        "timeouts": np.zeros((T, E), bool),
        "timeout_critic_obs": np.zeros((T, E, DC), np.float32),
        "windows": np.zeros((T, E, 3), np.float32),
        "reward_terms": {"task/track": np.zeros((T, E), np.float32), "reg/action": np.zeros((T, E), np.float32)},
    }
    ret = np.zeros(E)
    for t in range(T):
        body["obs"][t], body["critic_obs"][t] = env.obs(), env.critic_obs()
        a, lp = pol.act(body["obs"][t])
        body["actions"][t], body["log_probs"][t] = a, lp
        terms, done, timeout = env.step(a)
        for k, v in terms.items():
            body["reward_terms"][k][t] = v
        body["dones"][t], body["timeouts"][t] = done, timeout
        body["timeout_critic_obs"][t] = env.critic_obs()  # the state the episode was cut in (pre-reset)
        env.reset(done)
    body["last_critic_obs"] = env.critic_obs()
    if adp:  # the ADP prior: a term of reward_terms under the method table's name, like every method's
        body["reward_terms"]["prior/adp"] = np.full((T, E), 0.5, np.float32)
    del ret
    return body


def evaluate(pol: ActorPolicy, num_envs: int = 256, seed: int = 123) -> float:
    """Mean undiscounted task return of the deterministic policy over one episode (RNG state preserved)."""
    saved = np.random.get_state()  # noqa: NPY002
    np.random.seed(seed)  # noqa: NPY002
    env, ret = PointMass(num_envs), np.zeros(num_envs)
    for _ in range(env.T):
        terms, _, _ = env.step(pol.mean_action(env.obs()))
        ret += terms["task/track"]
    np.random.set_state(saved)  # noqa: NPY002
    return float(ret.mean())


def _cfg(**over: Any) -> PPOConfig:
    base: dict[str, Any] = {
        "method": "vanilla",
        "actor_hidden": (32, 32),
        "critic_hidden": (32, 32),
        "max_policy_lag": 0,
        "precision": "fp32",
        "symmetry_augment": False,  # the synthetic tasks have no G1 mirror maps; the symmetry tests pass their own
    }
    return dataclasses.replace(PPOConfig(), **{**base, **over})


def _core(cfg: PPOConfig, seed: int = 0) -> LearnerCore:
    # the synthetic tasks here have all-negative rewards (-distance): eq. 1 exactly as written, no
    # only-positive clip (that clip is for the locomotion reward, tests/test_reward.py)
    return LearnerCore(cfg, RewardConfig(only_positive=False), obs_dim=DO, critic_obs_dim=DC, action_dim=DA, seed=seed)


def _policy(core: LearnerCore) -> ActorPolicy:
    c = core.cfg
    return ActorPolicy.from_weights(
        core.export_weights(), hidden=c.actor_hidden, activation=c.activation, obs_clip=c.obs_clip
    )


def test_ppo_learns_point_mass_reaching() -> None:
    # fixed seeds; the initial (near-zero-mean) policy scores about -10; after 10 updates of 64 envs x 24 steps
    # it scores about -2.3 (measured: -10.26 -> -2.33). Asserted: an improvement of at least 5 in mean episode return.
    torch.manual_seed(0)
    np.random.seed(0)  # noqa: NPY002
    core, env = _core(_cfg()), PointMass(64)
    initial = evaluate(_policy(core))
    for _ in range(10):
        core.submit(rollout(env, _policy(core), 24))
        m = core.update()
        assert all(np.isfinite(v) for v in m.values())
    final = evaluate(_policy(core))
    print(f"point mass: initial {initial:.2f} final {final:.2f}")
    assert final > initial + 5.0, (initial, final)
    assert core.version == 10 and m["learner/version"] == 10 and m["method/vanilla"] == 1.0


# the point mass is symmetric under x -> -x, g -> -g (critic: (x, g, g - x, t) -> (-x, -g, -(g - x), t)), a -> -a
POINT_MIRROR = PolicyMirror(
    SignedPermutation(np.arange(2), np.array([-1.0, -1.0], np.float32)),
    SignedPermutation(np.arange(4), np.array([-1.0, -1.0, -1.0, 1.0], np.float32)),
    SignedPermutation(np.arange(1), np.array([-1.0], np.float32)),
)


def test_symmetry_augmentation_trains_on_the_mirrors_and_makes_the_policy_symmetric() -> None:
    """Same seeds, 10 updates with and without ``ppo.symmetry_augment``: with it each update sees twice the samples,
    the policy still learns, and its asymmetry |mu(M o) - M mu(o)| (``ppo/mirror_error``) ends well below the
    unaugmented run's (measured: 0.019 against 0.053)."""
    out = {}
    for augment in (False, True):
        torch.manual_seed(0)
        np.random.seed(0)  # noqa: NPY002
        cfg = _cfg(symmetry_augment=augment)
        core = LearnerCore(
            cfg, RewardConfig(only_positive=False), obs_dim=DO, critic_obs_dim=DC, action_dim=DA, mirror=POINT_MIRROR
        )
        env = PointMass(64)
        initial = evaluate(_policy(core))
        for _ in range(10):
            core.submit(rollout(env, _policy(core), 24))
            m = core.update()
        assert m["ppo/samples"] == (2 if augment else 1) * 64 * 24
        assert m["ppo/symmetry_augment"] == float(augment)
        out[augment] = (evaluate(_policy(core)) - initial, m["ppo/mirror_error"])
        # the normaliser saw both sides: its mean is the mirror of itself
        if augment:
            np.testing.assert_allclose(core.obs_norm.mean, -core.obs_norm.mean, atol=1e-9)
    print("symmetry (gain, mirror error): off", out[False], "on", out[True])
    assert out[True][0] > 5.0 and out[False][0] > 5.0
    assert out[True][1] < 0.5 * out[False][1]
    with pytest.raises(ValueError, match="mirror"):
        LearnerCore(_cfg(symmetry_augment=True), RewardConfig(), obs_dim=DO, critic_obs_dim=DC, action_dim=DA)


def test_augmented_batch_holds_the_mirrors_normalised_by_the_producing_version() -> None:
    """The batch builder itself, with a mirror that also permutes (swaps x and g; the critic's four entries in
    pairs) and a chunk two versions old: the second half is the mirrored obs normalised with the stats version 0
    was published with, the mirrored actions, the critic's values of the mirrored states, and the first half's
    advantages, returns and behaviour log-probs."""
    mirror = PolicyMirror(
        SignedPermutation(np.array([1, 0]), np.array([1.0, -1.0], np.float32)),
        SignedPermutation(np.array([2, 3, 0, 1]), np.array([1.0, -1.0, 1.0, 1.0], np.float32)),
        SignedPermutation(np.arange(1), np.array([-1.0], np.float32)),
    )
    torch.manual_seed(3)
    np.random.seed(3)  # noqa: NPY002
    core = LearnerCore(
        _cfg(symmetry_augment=True, max_policy_lag=2),
        RewardConfig(only_positive=False),
        obs_dim=DO,
        critic_obs_dim=DC,
        action_dim=DA,
        mirror=mirror,
    )
    env = PointMass(16)
    old = rollout(env, _policy(core), 8)  # by version 0
    _train(core, env, 2)
    assert core.version == 2 and not np.allclose(core.norm_history[0].mean, core.obs_norm.mean)
    chunk = core.parse_chunk(old)
    b = core._chunk_batch(chunk)
    n = chunk.steps
    assert b["obs"].shape[0] == 2 * n
    want_obs = core.norm_history[0].normalize_torch(torch.from_numpy(mirror.obs(chunk.obs))).reshape(n, -1)
    want_cobs = core.critic_norm.normalize_torch(torch.from_numpy(mirror.critic_obs(chunk.critic_obs))).reshape(n, -1)
    torch.testing.assert_close(b["obs"][n:], want_obs)
    torch.testing.assert_close(b["critic_obs"][n:], want_cobs)
    torch.testing.assert_close(b["actions"][n:], -b["actions"][:n])
    with torch.no_grad():
        torch.testing.assert_close(b["old_values"][n:], core.critic(want_cobs))
    for k in ("advantages", "returns", "old_log_probs"):
        torch.testing.assert_close(b[k][n:], b[k][:n])


def _train(core: LearnerCore, env: PointMass, iters: int) -> None:
    for _ in range(iters):
        core.submit(rollout(env, _policy(core), 8))
        core.update()


def test_resume_k_plus_k_equals_2k_bitwise(tmp_path: Path) -> None:
    cfg, K = _cfg(actor_hidden=(16,), critic_hidden=(16,), num_epochs=2, num_minibatches=2), 3
    torch.manual_seed(7)
    np.random.seed(7)  # noqa: NPY002
    ref, env_ref = _core(cfg, seed=3), PointMass(16)
    _train(ref, env_ref, 2 * K)

    torch.manual_seed(7)
    np.random.seed(7)  # noqa: NPY002
    first, env = _core(cfg, seed=3), PointMass(16)
    _train(first, env, K)
    payload = first.checkpoint_payload(config=config_to_dict(Config()), discriminator_ref="disc/ckpt_000003.pt")
    payload["env"] = env.state()  # the synthetic actor's state rides along (a real actor checkpoints its own)
    ck.save_checkpoint(tmp_path, K, payload, keep_last=2)
    del first, env
    torch.manual_seed(999)  # scramble the process RNG: the checkpoint must restore it
    np.random.seed(999)  # noqa: NPY002

    found = ck.load_latest(tmp_path)
    assert found is not None
    state = found[1]
    resumed, env2 = _core(cfg, seed=42), PointMass(16)  # a different init seed: everything comes from the file
    assert state["method"] == "vanilla" and state["iteration"] == K and state["config"]["ppo"]["gamma"] == 0.99
    assert state["discriminator_ref"] == "disc/ckpt_000003.pt"
    resumed.restore(state)
    env2.load(state["env"])
    _train(resumed, env2, K)

    assert resumed.version == ref.version == 2 * K
    for a, b in zip(ref.state_dict()["actor"].values(), resumed.state_dict()["actor"].values(), strict=True):
        assert torch.equal(a, b)
    for a, b in zip(ref.critic.parameters(), resumed.critic.parameters(), strict=True):
        assert torch.equal(a, b)
    np.testing.assert_array_equal(ref.obs_norm.var, resumed.obs_norm.var)
    assert ref.ppo.learning_rate == resumed.ppo.learning_rate


def test_stale_chunks_dropped_and_lag_histogram() -> None:
    core, env = _core(_cfg(max_policy_lag=1, chunks_per_update=2)), PointMass(4)
    old = rollout(env, _policy(core), 4)  # version 0
    assert core.submit(old) and core.submit(rollout(env, _policy(core), 4))
    core.update()  # -> version 1
    v1 = rollout(env, _policy(core), 4)
    assert core.submit(old)  # lag 1: accepted
    assert core.submit(v1)
    m = core.update()  # -> version 2; one chunk at lag 1, one at lag 0
    assert m["policy_lag/0"] == 1 and m["policy_lag/1"] == 1
    assert not core.submit(old)  # lag 2 > 1: dropped
    assert core.counters["chunks_dropped_stale"] == 1
    # a chunk queued at lag 1 that turns stale when the version moves on is purged and counted
    core.submit(rollout(env, _policy(core), 4))
    core.submit(rollout(env, _policy(core), 4))
    core.submit(v1)  # queued third at lag 1; the update takes the first two and moves to version 3
    core.update()
    assert core.version == 3 and len(core.queue) == 0 and core.counters["chunks_dropped_stale"] == 2


def test_done_seq_reports_each_actors_chunks_that_wait_no_longer() -> None:
    """What the actors' flow control reads (services/actor/flow.py): per actor the highest seq used or dropped."""
    core, env = _core(_cfg(max_policy_lag=1, chunks_per_update=2, max_queue_chunks=3)), PointMass(2)

    def chunk(actor: str, seq: int) -> dict[str, Any]:
        return {**rollout(env, _policy(core), 2), "actor_id": actor, "seq": seq}

    old = chunk("a", 0)  # version 0
    for body in (old, chunk("b", 0), chunk("a", 1)):
        core.submit(body)
    assert core.done_seq == {} and "done_seq" in core.export_weights()
    core.update()  # -> version 1; used a:0 and b:0, a:1 still queued
    assert core.export_weights()["done_seq"] == {"a": 0.0, "b": 0.0}
    core.submit(chunk("b", 1))
    core.update()  # -> version 2: used a:1, b:1
    assert core.done_seq == {"a": 1, "b": 1}
    assert not core.submit({**old, "seq": 2})  # made with version 0: stale on arrival, done all the same
    assert core.done_seq["a"] == 2
    core.submit(chunk("a", 0))  # actor a restarted (its counter began again): its old report is void
    assert "a" not in core.done_seq
    for seq in (2, 3, 4):  # a full queue (a:0, b:2, b:3) pushes its oldest out: done too
        core.submit(chunk("b", seq))
    assert core.counters["chunks_dropped_queue_full"] == 1 and core.done_seq == {"b": 1, "a": 0}
    wire.validate("policy_weights", core.export_weights())


def test_bounded_queue_drops_oldest_and_reports_depth() -> None:
    core, env = _core(_cfg(max_queue_chunks=3)), PointMass(2)
    chunks = [rollout(env, _policy(core), 2) for _ in range(5)]
    for c in chunks:
        core.submit(c)
    assert len(core.queue) == 3 and core.metrics()["learner/queue_depth"] == 3.0
    assert core.counters["chunks_dropped_queue_full"] == 2
    m = core.update()
    assert m["learner/queue_depth"] == 0.0  # lag 0: the two remaining chunks turned stale and were purged


def test_bad_chunks_raise_naming_field_are_counted_and_learner_keeps_serving() -> None:
    core, env = _core(_cfg(method="adp")), PointMass(3)
    good = rollout(env, _policy(core), 4, adp=True)
    cases = {
        "obs": {**good, "obs": good["obs"][:, :, :1]},
        "log_probs": {**good, "log_probs": np.full((4, 3), np.nan, np.float32)},
        "timeouts": {**good, "timeouts": np.ones((4, 3), bool), "dones": np.zeros((4, 3), bool)},
        "reward_terms": {
            **good,
            "reward_terms": {k: v for k, v in good["reward_terms"].items() if k != "prior/adp"},
        },  # adp needs prior/adp
        "reward_terms.task/track": {**good, "reward_terms": {"task/track": np.zeros((4, 2), np.float32)}},
        "policy_version": {**good, "policy_version": 5},
        "last_critic_obs": {k: v for k, v in good.items() if k != "last_critic_obs"},
    }
    for field, body in cases.items():
        with pytest.raises(ChunkError) as info:
            core.submit(body)
        assert info.value.field == field, (field, str(info.value))
    assert core.counters["chunks_rejected"] == len(cases)
    assert core.submit(good)
    m = core.update()
    # eq. 1 with w = 1: total = track + action + 0.5 (the constant ADP reward)
    assert m["reward/r_D"] == pytest.approx(0.5)
    assert m["reward/total"] == pytest.approx(m["reward/r_G"] + m["reward/r_R"] + 0.5, abs=1e-5)


def test_normaliser_frozen_within_version_and_published() -> None:
    core, env = _core(_cfg()), PointMass(8)
    w0 = core.export_weights()
    np.testing.assert_array_equal(w0["obs_norm"]["mean"], np.zeros(DO))
    chunk = rollout(env, _policy(core), 6)
    core.submit(chunk)
    core.update()
    w1 = core.export_weights()
    assert w1["version"] == 1
    np.testing.assert_allclose(w1["obs_norm"]["mean"], chunk["obs"].reshape(-1, DO).mean(0), rtol=1e-6)
    assert w1["obs_norm"]["count"] == 6 * 8


def test_weights_and_chunk_pass_the_wire_schemas() -> None:
    core, env = _core(_cfg(method="adp")), PointMass(3)
    body = wire.decode(wire.encode("policy_weights", core.export_weights()), expect="policy_weights").body
    pol = ActorPolicy.from_weights(
        body, hidden=core.cfg.actor_hidden, activation=core.cfg.activation, obs_clip=core.cfg.obs_clip
    )
    chunk = rollout(env, pol, 4, adp=True)
    chunk.pop("timeout_critic_obs")  # not (yet) a field of rollout_chunk v1: the learner falls back to V(s_t)
    decoded = wire.decode(wire.encode("rollout_chunk", chunk), expect="rollout_chunk").body
    assert core.submit(decoded)
    assert np.isfinite(core.update()["ppo/value"])


def test_chunks_of_another_learner_incarnation_are_dropped_as_stale() -> None:
    """A restarted learner counts versions from 0 again: a chunk that acted with the old process' version 0 is
    not ours, though its version matches (it is dropped and counted, not trained on)."""
    old, new, env = _core(_cfg()), _core(_cfg()), PointMass(2)
    assert old.incarnation != new.incarnation and len(new.incarnation) == 32  # uuid4 hex
    assert new.export_weights()["incarnation"] == new.incarnation
    foreign = {**rollout(env, _policy(old), 3), "policy_incarnation": old.incarnation}
    assert not new.submit(foreign)
    assert new.counters["chunks_dropped_stale"] == 1 and new.counters["chunks_dropped_incarnation"] == 1
    assert len(new.queue) == 0
    assert new.submit({**foreign, "policy_incarnation": new.incarnation})  # the same data from our own weights
    with pytest.raises(ChunkError) as info:  # a chunk that names no incarnation is rejected (rollout_chunk v2)
        new.submit({k: v for k, v in foreign.items() if k != "policy_incarnation"})
    assert info.value.field == "policy_incarnation" and new.counters["chunks_rejected"] == 1
    assert len(new.queue) == 1


def test_extreme_but_finite_chunks_are_rejected_naming_the_field() -> None:
    """A reward of 1e38 is finite but overflows the returns; bounds from PPOConfig (max_abs_*) reject it."""
    core, env = _core(_cfg(method="adp")), PointMass(2)
    good = rollout(env, _policy(core), 3, adp=True)
    big = np.full((3, 2), 1e38, np.float32)
    cases = {
        "reward_terms.task/track": {**good, "reward_terms": {**good["reward_terms"], "task/track": big}},
        "reward_terms.prior/adp": {
            **good,
            "reward_terms": {
                **good["reward_terms"],  # > max_abs_reward = 1e4
                "prior/adp": np.full((3, 2), 2e4, np.float32),
            },
        },
        "obs": {**good, "obs": np.full_like(good["obs"], 2e6)},  # > max_abs_obs = 1e6
        "critic_obs": {**good, "critic_obs": np.full_like(good["critic_obs"], -2e6)},
        "log_probs": {**good, "log_probs": np.full((3, 2), -2e4, np.float32)},  # > max_abs_log_prob = 1e4
    }
    for field, body in cases.items():
        with pytest.raises(ChunkError, match="exceeds the bound") as info:
            core.submit(body)
        assert info.value.field == field
    assert core.counters["chunks_rejected"] == len(cases)
    assert core.submit(good) and core.update()["learner/version"] == 1.0


def test_batch_without_a_finite_step_is_skipped_not_fatal() -> None:
    """NaN rewards that got past validation (a numerical blow-up) make every PPO step non-finite: the batch is
    dropped and counted, parameters and version stay, and the next good batch trains. Only non-finite
    parameters stop the learner."""
    core, env = _core(_cfg()), PointMass(4)
    bad = core.parse_chunk(rollout(env, _policy(core), 4))
    bad.rewards[:] = np.nan  # -> NaN advantages -> every loss NaN, so no PPO step of the batch is finite
    core.queue.append(bad)
    before = {k: v.clone() for k, v in core.actor.state_dict().items()}
    m = core.update()
    assert m["learner/batch_skipped"] == 1.0 and core.version == 0
    assert core.counters["batches_skipped_nonfinite"] == 1 and core.counters["chunks_dropped_nonfinite"] == 1
    assert all(torch.equal(before[k], v) for k, v in core.actor.state_dict().items())
    assert core.submit(rollout(env, _policy(core), 4))
    m = core.update()
    assert "learner/batch_skipped" not in m and core.version == 1 and m["ppo/minibatch_updates"] > 0
    assert core.submit(rollout(env, _policy(core), 4))
    with torch.no_grad():
        next(core.critic.parameters()).fill_(float("nan"))  # the parameters themselves went bad: fatal
    with pytest.raises(NonFiniteError, match="non-finite"):
        core.update()


def _unbalanced(m: dict[str, float]) -> int:
    """accepted - every bucket an accepted chunk can end in (services/stack/chaos.learner_balance's identity)."""
    from services.stack.chaos import learner_balance

    return learner_balance({k.removeprefix("learner/"): v for k, v in m.items()})["unbalanced_accepted"]


def test_counters_balance_when_scraped_in_the_middle_of_an_update() -> None:
    """The service's scrape does not wait for an update: read mid-update, the chunks the update took off the
    queue are `chunks_in_update`, so accepted = used + ... + queued + in_update holds then too (session 17's CI
    read 2 chunks as unbalanced in the partition check before)."""
    core, env = _core(_cfg(chunks_per_update=2)), PointMass(4)
    for _ in range(3):
        assert core.submit(rollout(env, _policy(core), 4))
    seen: list[dict[str, float]] = []
    inner = core.ppo.update

    def update_and_scrape(batch: Any) -> dict[str, float]:
        seen.append(core.metrics())  # what a scrape thread sees while the PPO epochs run
        return inner(batch)

    core.ppo.update = update_and_scrape  # type: ignore[method-assign]
    core.update()
    mid, after = seen[0], core.metrics()
    assert mid["learner/chunks_in_update"] == 2 and mid["learner/queue_depth"] == 1, mid
    assert mid["learner/chunks_used_total"] == 0 and _unbalanced(mid) == 0, mid
    assert after["learner/chunks_in_update"] == 0 and after["learner/chunks_used_total"] == 2, after
    assert _unbalanced(after) == 0, after


def test_an_update_that_raises_counts_its_chunks_and_the_learner_goes_on() -> None:
    """Any failure inside an update (the service records it and keeps serving) ends its chunks as
    `chunks_dropped_failed_update`: none is lost from the balance, and the next update trains."""
    core, env = _core(_cfg()), PointMass(4)
    assert core.submit(rollout(env, _policy(core), 4))
    inner = core.ppo.update

    def broken(batch: Any) -> dict[str, float]:
        raise RuntimeError("injected failure inside the PPO update")

    core.ppo.update = broken  # type: ignore[method-assign]
    with pytest.raises(RuntimeError, match="injected"):
        core.update()
    m = core.metrics()
    assert m["learner/chunks_dropped_failed_update_total"] == 1 and m["learner/chunks_in_update"] == 0, m
    assert _unbalanced(m) == 0 and core.version == 0, m
    core.ppo.update = inner  # type: ignore[method-assign]
    assert core.submit(rollout(env, _policy(core), 4))
    core.update()
    assert core.version == 1 and _unbalanced(core.metrics()) == 0


@pytest.mark.parametrize("method", methods.NAMES)
def test_the_prior_term_is_composed_the_same_way_for_every_method(method: str) -> None:
    """Eq. 1 for every method of the table: r^D is the chunk's term under ``reward_term``, weighted by w_D (0
    without a prior), logged as reward/r_D; a method with a prior rejects a chunk without its term."""
    spec = methods.spec(method)
    reward = dataclasses.replace(RewardConfig(), w_G=2.0, w_D=0.5, w_R=1.0, only_positive=False)
    core = LearnerCore(_cfg(method=method), reward, obs_dim=DO, critic_obs_dim=DC, action_dim=DA, seed=0)
    env = PointMass(2)
    body = rollout(env, _policy(core), 3)
    track, action = body["reward_terms"]["task/track"], body["reward_terms"]["reg/action"]
    if spec.reward_term is not None:
        with pytest.raises(ChunkError, match="needs the prior reward term") as info:
            core.submit(body)
        assert info.value.field == "reward_terms"
        body["reward_terms"][spec.reward_term] = np.full((3, 2), 0.75, np.float32)
    assert core.submit(body)
    chunk = core.queue[-1]
    r_d = 0.75 if spec.reward_term else 0.0
    np.testing.assert_allclose(
        chunk.rewards, 2.0 * track + 1.0 * action + (0.5 if spec.reward_term else 0) * r_d, rtol=1e-6
    )
    assert chunk.reward_metrics["reward/r_D"] == pytest.approx(r_d)
