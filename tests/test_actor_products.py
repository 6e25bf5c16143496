"""Product inputs of the policy (``ppo.command_clock_inputs``, networks.GaussianActor ``products``, docs/learner.md
(s)): the product columns by hand, zero-init, the mirror, every loader rebuilding the net from its weights, the
refit's expansion of a product, and an older checkpoint widened on resume into the same function."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from common.config import config_to_dict, load_config
from common.env import observations, symmetry
from common.rl.networks import ActorPolicy, GaussianActor, RunningMeanStd, actor_dims, first_linear, refit_first_layer
from common.store.checkpoint import load_checkpoint, save_checkpoint
from common.wire.codec import WireError
from services.actor.core import ActorCore
from services.eval.rollout import ControllerError, load_policy_parts
from services.learner.core import learner_for_task

LEGS_WAIST = 15


def test_the_pairs_are_the_yaw_command_and_the_clock_of_the_newest_frame() -> None:
    # 3 gyro + 3 gravity + 29 + 29 joints + 15 previous actions = 79: command at 79..81, clock at 82..83
    assert observations.actor_products(True, LEGS_WAIST) == ((81, 82), (81, 83))
    assert observations.actor_products(False, LEGS_WAIST) == ()
    layout = {n: (a, b) for n, a, b in observations.actor_obs_layout(LEGS_WAIST)}
    assert layout["command"] == (79, 82) and layout["clock"] == (82, 84)


def test_product_inputs_by_hand_and_zero_at_init() -> None:
    torch.manual_seed(0)
    net = GaussianActor(4, 2, [8], "elu", -1.0, products=[(0, 3), (1, 2)])
    first = first_linear(net.mean_net)
    assert first.weight.shape == (8, 6)
    assert torch.count_nonzero(first.weight[:, 4:]) == 0  # the products start without effect
    x = torch.tensor([[2.0, -1.0, 0.5, 3.0]])
    torch.testing.assert_close(net.net_input(x), torch.tensor([[2.0, -1.0, 0.5, 3.0, 6.0, -0.5]]))
    plain = GaussianActor(4, 2, [8], "elu", -1.0)
    with torch.no_grad():
        for k, p in plain.state_dict().items():
            q = net.state_dict()[k]
            p.copy_(q[:, :4] if k == "mean_net.0.weight" else q)
    torch.testing.assert_close(net(x), plain(x))  # zero columns: the same function as the net without them
    # the products get a gradient of their own: d mu / d W[:, 4] = input 6.0 times the upstream gradient
    net(x).sum().backward()
    assert first.weight.grad is not None and first.bias.grad is not None
    assert torch.count_nonzero(first.weight.grad[:, 4]) > 0
    torch.testing.assert_close(first.weight.grad[:, 4], 6.0 * first.bias.grad)
    with pytest.raises(ValueError, match="indices"):
        GaussianActor(4, 2, [8], "elu", -1.0, products=[(0, 4)])


def test_the_products_are_mirror_invariant() -> None:
    mirror = symmetry.actor_obs(observations_joint_names())
    rng = np.random.default_rng(0)
    o = rng.normal(size=(16, observations.actor_obs_dim(LEGS_WAIST))).astype(np.float32)
    pairs = observations.actor_products(True, LEGS_WAIST)
    prod = lambda x: np.stack([x[:, i] * x[:, j] for i, j in pairs], 1)  # noqa: E731
    np.testing.assert_allclose(prod(mirror(o)), prod(o))


def observations_joint_names() -> list[str]:
    from common.robot.names import joint_group

    return list(joint_group(load_config().env.active_joints))


def test_every_loader_rebuilds_the_net_from_its_weights(tmp_path: Path) -> None:
    cfg = load_config(overrides=["ppo.command_clock_inputs=true"])
    learner = learner_for_task(cfg, seed=3)
    assert learner.actor.products == observations.actor_products(True, LEGS_WAIST)
    with torch.no_grad():  # weights on the products, so a loader that dropped them would differ
        first_linear(learner.actor.mean_net).weight[:, -2:] = 0.5
    do = learner.dims[0]
    assert actor_dims(learner.actor.numpy_params()) == (do, LEGS_WAIST, learner.actor.products)
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(5, do)).astype(np.float32)
    obs[:, 81] = 0.7  # a turn command
    want = ActorPolicy(learner.actor, learner.obs_norm, 0).mean_action(obs)
    wire = ActorPolicy.from_weights(
        learner.export_weights(), hidden=cfg.ppo.actor_hidden, activation=cfg.ppo.activation, obs_clip=10.0
    )
    np.testing.assert_allclose(wire.mean_action(obs), want, rtol=1e-6, atol=1e-6)
    payload = learner.checkpoint_payload(config=config_to_dict(cfg))
    path = save_checkpoint(tmp_path, learner.version, payload, keep_last=1)
    actor, norm = load_policy_parts(str(path), cfg, do, LEGS_WAIST)
    np.testing.assert_allclose(ActorPolicy(actor, norm, 0).mean_action(obs), want, rtol=1e-6, atol=1e-6)
    # a checkpoint from newer code, whose stored config has a key this code lacks: a clear error, no traceback
    newer = config_to_dict(cfg)
    newer["env"]["a_key_from_newer_code"] = 1.0
    path = save_checkpoint(tmp_path / "newer", 1, learner.checkpoint_payload(config=newer), keep_last=1)
    with pytest.raises(ControllerError, match="stored config is not one this code reads.*a_key_from_newer_code"):
        load_policy_parts(str(path), cfg, do, LEGS_WAIST)
    other = dict(learner.actor.numpy_params())
    other["input_products"] = np.array([[81.0, 82.0], [80.0, 83.0]], np.float32)
    with pytest.raises(ValueError, match="input_products"):
        learner.actor.load_numpy_params(other)


def test_refit_expands_a_product_exactly() -> None:
    torch.manual_seed(2)
    layer = torch.nn.Linear(3 + 1, 5)
    old, new = RunningMeanStd(3), RunningMeanStd(3)
    old.mean, old.var = np.array([0.2, -0.1, 0.0]), np.array([0.5, 2.0, 1.0])
    new.mean, new.var = np.array([-0.3, 0.4, 0.1]), np.array([1.5, 0.25, 4.0])
    x = torch.tensor([[0.3, -0.7, 1.1], [1.0, 0.2, -0.4]])

    def out(lay: torch.nn.Linear, norm: RunningMeanStd) -> torch.Tensor:
        y = norm.normalize_torch(x)
        return lay(torch.cat([y, y[:, :1] * y[:, 1:2]], 1))  # the product y_0 y_1 after the plain columns

    before = out(layer, old)
    refit_first_layer(layer, old, new, products=[(0, 1)])
    torch.testing.assert_close(out(layer, new), before, rtol=1e-5, atol=1e-5)


def test_an_older_checkpoint_resumes_widened_into_the_same_policy(tmp_path: Path) -> None:
    off = load_config(overrides=["ppo.command_clock_inputs=false"])
    on = load_config(overrides=["ppo.command_clock_inputs=true"])
    before = learner_for_task(off, seed=5)
    dist = before.actor.distribution(torch.randn(3, before.dims[0]))  # one Adam step: moments to widen
    dist.log_prob(torch.zeros(3, LEGS_WAIST)).sum().backward()
    before.ppo.actor_opt.step()
    path = save_checkpoint(tmp_path, before.version, before.checkpoint_payload(config=config_to_dict(off)), keep_last=1)
    after = learner_for_task(on, seed=9)
    after.restore(load_checkpoint(path), restore_rng=False)
    obs = np.random.default_rng(2).normal(size=(4, before.dims[0])).astype(np.float32)
    np.testing.assert_allclose(
        ActorPolicy(after.actor, after.obs_norm, 0).mean_action(obs),
        ActorPolicy(before.actor, before.obs_norm, 0).mean_action(obs),
        rtol=1e-6,
        atol=1e-6,
    )
    assert torch.count_nonzero(first_linear(after.actor.mean_net).weight[:, -2:]) == 0
    # its Adam moments were widened with it (zeros for the new columns), so the next step runs
    state = after.ppo.actor_opt.state_dict()["state"]
    assert len(state) == len(list(after.actor.parameters()))
    assert all(tuple(state[i]["exp_avg"].shape) == tuple(p.shape) for i, p in enumerate(after.actor.parameters()))
    at = [n for n, _ in after.actor.named_parameters()].index("mean_net.0.weight")
    assert torch.count_nonzero(state[at]["exp_avg_sq"][:, -2:]) == 0
    after.actor(torch.randn(3, after.dims[0])).square().sum().backward()
    after.ppo.actor_opt.step()


def test_an_actor_takes_only_weights_with_its_own_product_inputs() -> None:
    cfg = load_config(overrides=["ppo.command_clock_inputs=true"])
    actor = ActorCore(cfg, "products", num_envs=1)
    weights = learner_for_task(cfg, seed=1).export_weights()
    assert actor.load_weights(weights) == 0
    other = {**weights, "params": {**weights["params"], "input_products": np.array([[81, 82], [80, 83]], np.float32)}}
    without = learner_for_task(load_config(overrides=["ppo.command_clock_inputs=false"]), seed=1).export_weights()
    for bad, field in ((other, "params.input_products"), (without, "params")):
        before = actor.counters["weights_rejected_total"]
        with pytest.raises(WireError) as e:
            actor.check_weights(bad)
        assert e.value.field == field and actor.counters["weights_rejected_total"] == before + 1
