"""The actor's rollout worker in-process: chunk shapes and wire schema, learner weights in, learner accepts the
chunk, behaviour log-probs, the ADP reward from a real discriminator, bad weights."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from common import methods
from common.config import Config, load_config
from common.prior import features
from common.prior.discriminator import Discriminator
from common.rl.networks import ActorPolicy
from common.wire import messages
from common.wire import messages as wire
from common.wire.codec import WireError
from services.actor.core import LOCAL_INCARNATION, ActorCore
from services.learner.core import LearnerCore, learner_for_task

T, E = 6, 3


def _cfg(method: str = "vanilla") -> Config:
    return load_config(
        overrides=[
            f"ppo.method={method}",
            "ppo.actor_hidden=[64, 32]",
            "ppo.critic_hidden=[64, 32]",
            "env.push_interval_s=[0.04, 0.06]",
            'env.push_curriculum="level"',
        ]
    )


def _learner(cfg: Config, core: ActorCore) -> LearnerCore:
    return learner_for_task(cfg, seed=0)


def test_chunk_from_learner_weights_passes_the_wire_and_the_learner() -> None:
    cfg = _cfg()
    core = ActorCore(cfg, "a0", num_envs=E, seed=1)
    learner = _learner(cfg, core)
    weights = learner.export_weights()
    assert core.load_weights(wire.decode(wire.encode("policy_weights", weights)).body) == weights["version"]
    body = core.rollout(T)
    W = core.env.K * features.XI_DIM
    assert body["obs"].shape == (T, E, core.env.obs_dim) and body["critic_obs"].shape == (T, E, core.env.critic_obs_dim)
    assert body["actions"].shape == (T, E, core.A) and body["log_probs"].shape == (T, E)
    assert body["windows"].shape == (T, E, W) and body["policy_version"] == weights["version"]
    assert all(k.startswith(("task/", "reg/")) for k in body["reward_terms"])
    assert body["seq"] == 0 and core.rollout(2)["seq"] == 1
    # the first K-1 windows of an episode are padded with its first frame and marked invalid
    assert not body["window_valid"][: core.env.K - 1].any()
    back = wire.decode(wire.encode("rollout_chunk", body), expect="rollout_chunk").body
    assert learner.submit(back)
    # behaviour log-probs equal log pi(a|o) of the same version recomputed independently of the sampling path
    pol = ActorPolicy.from_weights(
        weights, hidden=cfg.ppo.actor_hidden, activation=cfg.ppo.activation, obs_clip=cfg.ppo.obs_clip
    )
    with torch.no_grad():
        o = pol.obs_norm.normalize_torch(torch.from_numpy(body["obs"].reshape(T * E, -1)))
        lp = pol.actor.distribution(o).log_prob(torch.from_numpy(body["actions"].reshape(T * E, -1))).sum(-1)
    np.testing.assert_allclose(lp.numpy().reshape(T, E), body["log_probs"], atol=1e-4)
    wm = core.windows_message(body)
    assert wm["windows"].shape == (int(body["window_valid"].sum()), W)
    if len(wm["windows"]):
        wire.encode("feature_windows", wm)
    else:  # an episode's first K-1 windows are all padded: the service sends no empty batch (N >= 1)
        with pytest.raises(WireError, match="'N' is 0"):
            wire.encode("feature_windows", wm)
    core.close()


def test_adp_reward_from_a_discriminator_before_publishing() -> None:
    cfg = _cfg("adp")
    W = 8 * features.XI_DIM
    torch.manual_seed(0)
    disc = Discriminator(np.zeros(W), np.ones(W), hidden=(32,))

    def reward_fn(windows: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        return disc.reward(windows, 1.0), disc.score(windows), 7

    core = ActorCore(cfg, "a1", num_envs=E, seed=2, reward_fn=reward_fn)
    core.init_policy(seed=0)
    T2 = 12  # K = 8: the windows of steps 0..6 are padded, 7..11 real (no env falls in 12 steps)
    body = core.rollout(T2)
    r_d = body["reward_terms"]["prior/adp"]  # the table's reward_term, like every method's prior
    assert body["d_version"] == 7 and r_d.shape == (T2, E) and "adp_reward" not in body
    valid = body["window_valid"]
    assert not valid[:7].any() and valid[7:].all()
    # eq. (10): r^D = c_D max(0, 1 - (D - 1)^2 / 4), recomputed from D of the same windows; 0 on padded windows
    d = disc.score(body["windows"].reshape(T2 * E, -1)).reshape(T2, E)
    expected = np.where(valid, np.maximum(0.0, 1 - (d - 1) ** 2 / 4), 0.0)
    np.testing.assert_allclose(r_d, expected, atol=1e-5)
    assert r_d[7:].max() > 0  # the real windows do get a reward
    wire.encode("rollout_chunk", body)
    learner = _learner(cfg, core)
    assert body["policy_incarnation"] == LOCAL_INCARNATION  # init_policy: no learner's weights
    # relabelled as if the learner had published this policy: the learner takes r^D from the chunk
    assert learner.submit({**body, "policy_incarnation": learner.incarnation})
    core.close()


@pytest.mark.parametrize("method", methods.NAMES)
def test_every_method_puts_its_prior_into_reward_terms_under_the_table_name(method: str) -> None:
    """The actor asks the method table (common/methods.py): r^D under ``reward_term`` for every method, the
    discriminator version only for an adversarial prior, kinematic windows exactly when the prior scores them."""
    spec = methods.spec(method)
    cfg = _cfg(method)

    class Clusters:  # stands in for eq. 11's model: 0.25 everywhere
        def reward(self, w: np.ndarray, _cmd: np.ndarray) -> np.ndarray:
            return np.full(len(w), 0.25)

    core = ActorCore(
        cfg,
        "a5",
        num_envs=2,
        seed=5,
        dynamics_model=Clusters(),  # type: ignore[arg-type]
        reward_fn=lambda w: (np.full(len(w), 0.5), np.zeros(len(w)), 3),
    )
    core.init_policy()
    body = core.rollout(10)
    priors = {k for k in body["reward_terms"] if k.startswith("prior/")}
    assert priors == ({spec.reward_term} if spec.reward_term else set())
    assert ("d_version" in body) == spec.has_discriminator
    assert ("kin_windows" in body) == (spec.prior_input == "kinematic")
    if spec.reward_term:
        got = body["reward_terms"][spec.reward_term]
        assert set(np.unique(got)) <= {0.0, 0.5 if spec.has_discriminator else 0.25} and got.max() > 0
    wire.encode("rollout_chunk", body)
    core.close()


def test_bad_weights_are_rejected_naming_the_field_and_the_old_policy_stays() -> None:
    cfg = _cfg()
    core = ActorCore(cfg, "a2", num_envs=2, seed=3)
    with pytest.raises(RuntimeError, match="no policy"):
        core.rollout(1)
    core.init_policy()
    good = core.policy
    learner = _learner(cfg, core)
    w = learner.export_weights()
    bad = dict(w, params={k: v for k, v in w["params"].items() if k != "log_std"})
    with pytest.raises(ValueError, match="log_std"):
        core.load_weights(bad)
    assert core.policy is good and core.counters["weights_rejected_total"] == 1
    body = core.rollout(2)  # keeps serving with the old policy
    assert np.isfinite(body["obs"]).all()
    assert messages.ROLLOUT_CHUNK.name == "rollout_chunk"
    core.close()


def test_dynamics_reward_baseline_is_computed_in_the_actor(quick_dataset: object) -> None:
    from common.prior.dynamics_reward import DynamicsRewardModel, commands_from_windows
    from common.reference.dataset import ReferenceDataset

    cfg = _cfg("dynamics_reward")
    model = DynamicsRewardModel.from_config(ReferenceDataset(str(quick_dataset)).cluster_stats(), cfg.discriminator)
    core = ActorCore(cfg, "a3", num_envs=E, seed=4, dynamics_model=model)
    core.init_policy()
    T2 = 10  # K = 8: steps 7..9 have real windows
    body = core.rollout(T2)
    w = body["windows"].reshape(T2 * E, -1)
    valid = body["window_valid"].reshape(-1)
    assert valid.any() and not valid.all()
    np.testing.assert_allclose(
        body["reward_terms"]["prior/dynamics_reward"].reshape(-1),
        np.where(valid, model.reward(w, commands_from_windows(w, core.env.K)), 0.0),
        rtol=1e-5,
    )
    learner = _learner(cfg, core)
    assert learner.submit({**body, "policy_incarnation": learner.incarnation})  # relabelled: see above
    core.close()


def test_amp_windows_are_filtered_by_their_own_length() -> None:
    """AMP windows are AMP_WINDOW (2) frames long: only an episode's first window is padded, not the first K-1."""
    K_AMP = features.AMP_WINDOW

    cfg = _cfg("amp")
    W = K_AMP * features.KIN_DIM
    core = ActorCore(cfg, "a2", num_envs=E, seed=3, reward_fn=lambda w: (np.ones(len(w)), np.ones(len(w)), 0))
    core.init_policy(seed=0)
    body = core.rollout(T)
    wm = core.windows_message(body)
    # r^D (here 1 for every window) is 0 at the padded first window only: AMP's validity, not the K-frame one
    np.testing.assert_array_equal(body["reward_terms"]["prior/amp"][: K_AMP - 1], 0.0)
    np.testing.assert_array_equal(body["reward_terms"]["prior/amp"][K_AMP - 1 :], 1.0)
    # a fresh episode at t = 0: windows from t >= K_AMP - 1 are real (no env has ended yet in T=6 steps)
    assert not body["dones"].any()
    assert wm["windows"].shape == ((T - (K_AMP - 1)) * E, W)
    np.testing.assert_array_equal(wm["windows"], body["kin_windows"][K_AMP - 1 :].reshape(-1, W))
    core.close()


def test_the_curriculum_state_goes_actor_learner_checkpoint_fresh_actor() -> None:
    """A chunk carries its actor's curriculum state; the learner keeps the newest accepted one, checkpoints it and
    publishes it with its weights; a fresh actor (a resumed run, a restarted replica) starts from it, one that has
    rolled out keeps its own. Before, every resume began again at level 0 (results/adp-pushsucc-seed0: DR level
    0.78 -> 0 at its fourth start)."""
    cfg = load_config(
        overrides=[
            "ppo.method=vanilla",
            "ppo.actor_hidden=[64, 32]",
            "ppo.critic_hidden=[64, 32]",
            'env.push_curriculum="success"',
            "env.curriculum_up_s=0.0",  # the survival level rises every chunk
            "env.curriculum_down_s=0.0",
            "env.command_modes_start=2",  # a floor below the adopted 2 modes, so that they show
        ]
    )
    a = ActorCore(cfg, "cur-a", num_envs=E, seed=1)
    learner = _learner(cfg, a)
    a.load_weights(learner.export_weights())
    assert a.adopt_curriculum({"survival/level": 0.5, "push/level": 0.3, "command/active": 2.0})
    assert (a.env.level, a.env.push_level) == (0.5, 0.3)
    # the envs were reset at the adopted level: their link masses are randomised (at level 0 they were nominal)
    assert any(not np.array_equal(m.body_mass, a.env.model0.body_mass) for m in a.env.models)
    body = a.rollout(T)
    state = body["curriculum"]
    assert state == a.curriculum_state() and state["survival/level"] == pytest.approx(0.52)  # 0.5 + one step
    assert state["survival/steps"] == T * E and "push/exposure_s" in state and "command/active" in state
    assert learner.submit(wire.decode(wire.encode("rollout_chunk", body), expect="rollout_chunk").body)
    assert learner.curriculum == state
    # checkpointed: a learner restored from it publishes the same state (an older checkpoint has none)
    restored = _learner(cfg, a)
    restored.load_state_dict(learner.state_dict())
    assert restored.curriculum == state
    old = learner.state_dict()
    del old["curriculum"]
    restored.load_state_dict(old)
    assert restored.curriculum == {} and "curriculum" not in restored.export_weights()
    # a checkpointed state that no longer passes the check (bounds narrowed, file edited) is dropped, not published
    old["curriculum"] = {**state, "survival/level": 1.5}
    restored.load_state_dict(old)
    assert restored.curriculum == {}
    weights = wire.decode(wire.encode("policy_weights", learner.export_weights()), expect="policy_weights").body
    assert weights["curriculum"] == state
    b = ActorCore(cfg, "cur-b", num_envs=E, seed=2)
    b.load_weights(weights)
    assert b.curriculum_state() == state and b.env.level == state["survival/level"]
    assert b.env.push_level == state["push/level"] and b.counters["curriculum_adopted_total"] == 1
    assert b.env.commands.active.sum() == 2  # the command modes it had reached
    b.rollout(T)
    mine = b.curriculum_state()
    b.load_weights(weights)  # after its first chunk its own state is the newer one
    assert b.curriculum_state() == mine and b.counters["curriculum_adopted_total"] == 1
    a.close()
    b.close()
    # resumed with a larger env.command_modes_start: the saved 2 command modes become 4 at once
    more = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, command_modes_start=4))
    c = ActorCore(more, "cur-c", num_envs=E, seed=3)
    c.load_weights(weights)
    assert c.curriculum_state()["command/active"] == 4 and c.env.commands.active.sum() == 4
    c.close()
