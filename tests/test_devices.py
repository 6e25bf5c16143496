"""Scale-out (issue 13): a device per role, device-independent checkpoints, auto actor count, auto batch size.

What runs here (no GPU): the cpu path of every role, config validation, and checkpoints that cross devices —
a file whose storages are tagged ``cuda:0`` (written through torch's own serialisation with a location tagger
standing in for a CUDA process) loads with ``map_location='cpu'``, and every checkpoint loads onto the ``meta``
device. Training on CUDA itself is exercised by scripts/device/run_device.sh on a GPU machine only.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from test_learner_core import DO, PointMass, _cfg, _core, _policy, rollout

from cli.up_cmd import auto_actors, auto_nthread, parse_actors
from common.config import ConfigError, DiscriminatorConfig, load_config
from common.devices import DeviceError, autocast_device_type, resolve_device
from common.prior.discriminator import DiscriminatorTrainer
from common.reference.dataset import DatasetError
from common.store import checkpoint as ck
from services.discriminator.core import RewardCore, weights_body

NO_GPU = not torch.cuda.is_available()


# --- config ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("key", ["ppo.device", "discriminator.device", "env.device"])
def test_device_keys_take_auto_cpu_cuda_and_refuse_anything_else(key: str) -> None:
    for good in ("auto", "cpu", "cuda"):
        section, name = key.split(".")
        assert getattr(getattr(load_config(None, [f'{key}="{good}"']), section), name) == good
    with pytest.raises(ConfigError, match=rf"'{key}'.*'gpu'.*\['auto', 'cpu', 'cuda'\]"):
        load_config(None, [f'{key}="gpu"'])


def test_precision_is_checked_at_load_too() -> None:
    with pytest.raises(ConfigError, match=r"'ppo.precision'.*'fp16'"):
        load_config(None, ['ppo.precision="fp16"'])


def test_defaults_learner_and_discriminator_auto_actors_cpu_batch_auto() -> None:
    cfg = load_config()
    assert (cfg.ppo.device, cfg.discriminator.device, cfg.env.device) == ("auto", "auto", "cpu")
    assert cfg.ppo.chunks_per_update == 0


def test_resolve_device() -> None:
    assert resolve_device("cpu").type == "cpu"
    assert resolve_device("auto").type == ("cpu" if NO_GPU else "cuda")
    with pytest.raises(DeviceError, match="'env.device'"):
        resolve_device("tpu", "env.device")
    if NO_GPU:
        with pytest.raises(DeviceError, match=r"'ppo.device'.*no CUDA device"):
            resolve_device("cuda", "ppo.device")
    assert autocast_device_type(torch.device("cpu")) == "cpu"
    assert autocast_device_type(torch.device("cuda", 0)) == "cuda"  # a device object needs no GPU


# --- the cpu path of each role ---------------------------------------------------------------------------------
def test_learner_on_cpu_trains_and_publishes_numpy() -> None:
    core, env = _core(_cfg(device="cpu")), PointMass(8)
    assert core.device.type == "cpu" and core.ppo.device.type == "cpu"
    assert {p.device.type for p in core.actor.parameters()} == {"cpu"}
    core.submit(rollout(env, _policy(core), 12))
    m = core.update()
    assert m["learner/version"] == 1.0 and np.isfinite(m["ppo/value"])
    w = core.export_weights()
    assert all(isinstance(v, np.ndarray) and v.dtype == np.float32 for v in w["params"].values())
    assert isinstance(w["action_std"], np.ndarray)


def test_bf16_autocast_follows_the_network_device() -> None:
    core = _core(_cfg(device="cpu", precision="bf16"))
    ctx = core.ppo._autocast()
    assert isinstance(ctx, torch.autocast) and ctx.device == "cpu"


def _disc_cfg(**over: Any) -> DiscriminatorConfig:
    return dataclasses.replace(DiscriminatorConfig(), hidden=(16, 16), batch_size=32, **over)


def test_discriminator_trainer_and_replica_on_cpu() -> None:
    rng = np.random.default_rng(0)
    mean, std = np.zeros(6), np.ones(6)
    trainer = DiscriminatorTrainer(_disc_cfg(device="cpu"), mean, std, seed=0)
    assert trainer.device.type == "cpu" and trainer.disc.device.type == "cpu"
    m = trainer.update(rng.normal(1.0, 1.0, (32, 6)), rng.normal(-1.0, 1.0, (32, 6)))
    assert np.isfinite(m["disc/loss"]) and m["disc/skipped_nonfinite"] == 0.0
    body = weights_body(trainer.disc, version=1, dataset_id="d", reward_scale=1.0)
    assert all(isinstance(v, np.ndarray) for v in {**body["params"], **body["buffers"]}.values())
    replica = RewardCore(_disc_cfg(device="cpu"), "r0")
    assert replica.load_weights(body)
    windows = rng.normal(0.0, 1.0, (5, 6)).astype(np.float32)
    r, d, version = replica.rewards(windows)
    assert version == 1 and r.shape == (5,) and isinstance(d, np.ndarray)
    np.testing.assert_allclose(d, trainer.score(windows), rtol=1e-6, atol=1e-6)


def test_actor_sampler_on_cpu_matches_the_policy_density() -> None:
    from services.actor.core import FastSampler

    core = _core(_cfg(device="cpu"))
    pol = _policy(core)
    sampler = FastSampler(pol, torch.device("cpu"))
    obs = np.random.default_rng(1).normal(size=(7, DO)).astype(np.float32)
    a, lp = sampler.act(obs, torch.Generator().manual_seed(3))
    dist = pol.actor.distribution(pol.obs_norm.normalize_torch(torch.from_numpy(obs)))
    np.testing.assert_allclose(lp, dist.log_prob(torch.from_numpy(a)).sum(-1).detach().numpy(), rtol=1e-5, atol=1e-5)


# --- checkpoints across devices --------------------------------------------------------------------------------
def _train(core: Any, env: PointMass, n: int) -> None:
    for _ in range(n):
        core.submit(rollout(env, _policy(core), 12))
        core.update()


def _ckpt(tmp_path: Path) -> tuple[Path, Any]:
    torch.manual_seed(0)
    np.random.seed(0)  # noqa: NPY002
    core, env = _core(_cfg(device="cpu")), PointMass(8)
    _train(core, env, 2)
    path = ck.save_checkpoint(tmp_path, core.version, core.checkpoint_payload(config={}), keep_last=3)
    return path, core


def _tensors(obj: Any) -> Iterator[torch.Tensor]:
    if isinstance(obj, torch.Tensor):
        yield obj
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from _tensors(v)
    elif isinstance(obj, list | tuple):
        for v in obj:
            yield from _tensors(v)


def test_checkpoint_maps_onto_any_device(tmp_path: Path) -> None:
    path, core = _ckpt(tmp_path)
    on_cpu = torch.load(path, map_location="cpu", weights_only=True)
    on_meta = torch.load(path, map_location="meta", weights_only=True)  # a device with no data: shapes only
    cpu_t, meta_t = list(_tensors(on_cpu)), list(_tensors(on_meta))
    assert len(cpu_t) == len(meta_t) > 20
    assert {t.device.type for t in meta_t} == {"meta"}
    assert [(t.shape, t.dtype) for t in cpu_t] == [(t.shape, t.dtype) for t in meta_t]
    payload = ck.load_checkpoint(path, map_location="cpu")
    fresh = _core(_cfg(device="cpu"), seed=7)
    fresh.restore(payload, restore_rng=False)
    for a, b in zip(core.actor.state_dict().values(), fresh.actor.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_payload_tensors_are_stored_on_the_cpu(tmp_path: Path) -> None:
    # a CUDA learner's state dict holds CUDA tensors; save_checkpoint stores CPU copies (to_cpu): here the tree
    # walk is checked on the meta device, which (like CUDA) is not the CPU
    meta = {"w": torch.empty(3, 2, device="meta"), "nested": [{"b": torch.empty(4, device="meta")}], "n": 3}
    moved = ck.to_cpu({"w": torch.ones(3, 2), "nested": [{"b": torch.zeros(4)}], "n": 3})
    assert {t.device.type for t in _tensors(moved)} == {"cpu"} and moved["n"] == 3
    with pytest.raises(NotImplementedError):  # meta tensors have no data to copy: the walk reaches them all
        ck.to_cpu(meta)


_TAG_AS_CUDA = {"on": False}


def _tag_cpu_storage_as_cuda(storage: Any) -> str | None:
    return "cuda:0" if _TAG_AS_CUDA["on"] and storage.device.type == "cpu" else None


def _never_restore(_storage: Any, _location: str) -> None:
    return None


torch.serialization.register_package(1, _tag_cpu_storage_as_cuda, _never_restore)  # before torch's cpu tagger


@contextlib.contextmanager
def _written_by_a_cuda_process() -> Iterator[None]:
    """torch.save tags every storage with its device; while active, CPU storages are tagged 'cuda:0', which is
    byte for byte what a learner on a GPU writes when its tensors are not moved to the CPU first."""
    _TAG_AS_CUDA["on"] = True
    try:
        yield
    finally:
        _TAG_AS_CUDA["on"] = False


def test_checkpoint_from_a_cuda_process_loads_on_the_cpu(tmp_path: Path) -> None:
    torch.manual_seed(0)
    np.random.seed(0)  # noqa: NPY002
    core, env = _core(_cfg(device="cpu")), PointMass(8)
    _train(core, env, 2)
    with _written_by_a_cuda_process():
        path = ck.save_checkpoint(tmp_path, core.version, core.checkpoint_payload(config={}), keep_last=3)
    if NO_GPU:  # the file really names the GPU: torch refuses it without map_location
        with pytest.raises(RuntimeError, match="CUDA"):
            torch.load(path, weights_only=True)
    payload = ck.load_checkpoint(path)  # map_location='cpu': digest checks, every tensor on the CPU
    assert {t.device.type for t in _tensors(payload)} == {"cpu"}
    fresh = _core(_cfg(device="cpu"), seed=5)
    fresh.restore(payload, restore_rng=False)
    assert fresh.version == core.version == 2
    for a, b in zip(core.actor.state_dict().values(), fresh.actor.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    # the optimiser moments came along (the next update is the same as the uninterrupted core's)
    assert core.ppo.actor_opt.state_dict()["state"].keys() == fresh.ppo.actor_opt.state_dict()["state"].keys()
    found = ck.load_latest(tmp_path)
    assert found is not None and found[0] == path  # load_latest maps it too, nothing moved to rejected/


# --- many actors -----------------------------------------------------------------------------------------------
def test_auto_actors_rule() -> None:
    assert auto_actors(2, "adp", 16) == 1  # this machine: learner + D take both cores, still one actor
    assert auto_actors(1, "adp", 16) == 1
    assert auto_actors(2, "vanilla", 16) == 1
    assert auto_actors(16, "adp", 16) == 14  # the GPU box: 16 cores - learner - D
    assert auto_actors(16, "amp", 16) == 14
    assert auto_actors(16, "vanilla", 16) == 15
    assert auto_actors(16, "dynamics_reward", 16) == 15  # eq. 11 is computed in the actors: no D process
    assert auto_actors(64, "adp", 16) == 16  # stack.max_actors
    assert parse_actors(None, method="adp", max_actors=16, cores=16) == 14
    assert parse_actors("AUTO", method="adp", max_actors=16, cores=4) == 2
    assert parse_actors("3", method="adp", max_actors=16) == 3
    for bad in ("0", "-2", "many", "1.5"):
        with pytest.raises(ValueError, match="--actors"):
            parse_actors(bad, method="adp", max_actors=16)


def test_auto_rollout_threads_rule() -> None:
    assert auto_nthread(2, 1) == 2  # this machine: the lone actor also steps on the learner's idle time
    assert auto_nthread(2, 2) == 1
    assert auto_nthread(16, 14) == 1  # the GPU box
    assert auto_nthread(16, 4) == 2  # capped at 2, the count measured (docs/actor.md)
    assert auto_nthread(None, 1) == 1
    with pytest.raises(ConfigError, match="env.nthread"):
        load_config(overrides=["env.nthread=-2"])


def test_auto_chunks_per_update_gathers_one_chunk_per_actor() -> None:
    core, envs = _core(_cfg(chunks_per_update=0)), [PointMass(4) for _ in range(3)]
    assert core.chunks_per_update == 1  # no actor counted yet
    core.set_chunks_per_update(3)  # what the service does with the live actors' count
    assert core.chunks_per_update == 3
    for env in envs[:2]:
        core.submit(rollout(env, _policy(core), 6))
    assert not core.ready()
    core.submit(rollout(envs[2], _policy(core), 6))
    m = core.update()
    assert m["learner/batch_chunks"] == 3.0 and m["learner/batch_steps"] == 3 * 6 * 4
    core.set_chunks_per_update(0)  # every actor gone: still one chunk, never zero
    assert core.chunks_per_update == 1
    fixed = _core(_cfg(chunks_per_update=2))
    fixed.set_chunks_per_update(5)  # an explicit setting wins
    assert fixed.chunks_per_update == 2


# --- a prebuilt dataset, served without building ---------------------------------------------------------------
def test_dataset_no_build_serves_prebuilt_or_names_the_path(tmp_path: Path, quick_dataset: Path) -> None:
    import shutil

    from services.dataset.service import dataset_path, load_or_build

    cfg = load_config()
    with pytest.raises(DatasetError, match=r"quick.*--no-build.*adp dataset build --out"):
        load_or_build(cfg, tmp_path / "empty", quick=True, build=False)
    target = dataset_path(cfg, tmp_path / "data", quick=True)
    shutil.copytree(quick_dataset, target)
    ds = load_or_build(cfg, tmp_path / "data", quick=True, build=False)
    assert ds.K == cfg.dataset.window and len(ds.windows) > 0


# --- the scaling benchmark's pieces ----------------------------------------------------------------------------
def test_actor_counts_and_latency_window() -> None:
    from bench.bench_scaling import actor_counts, reward_latency
    from services.actor.service import LatencyWindow, timed

    assert actor_counts(1) == [1] and actor_counts(2) == [1, 2] and actor_counts(8) == [1, 2, 4, 8]
    assert actor_counts(14) == [1, 2, 4, 8, 14]
    window = LatencyWindow(size=100)
    assert np.isnan(window.metrics("q")["q_p50_seconds"]) and window.metrics("q")["q_samples"] == 0
    for ms in range(-50, 101):  # only the newest 100 stay: 1 ... 100 ms
        window.add(ms / 1e3)
    m = window.metrics("q")
    # numpy's linear quantile of 1..100: p50 = 50.5, p99 = 99 + 0.01 * (100 - 99) = 99.01
    assert (
        m["q_samples"] == 100
        and m["q_p50_seconds"] == pytest.approx(0.0505)
        and m["q_p99_seconds"] == pytest.approx(0.09901)
    )

    class Hist:
        def __init__(self) -> None:
            self.seen: list[float] = []

        def observe(self, v: float) -> None:
            self.seen.append(v)

    hist, w2 = Hist(), LatencyWindow()
    fn = timed(lambda x: x * 2, w2, hist, skip_first=1)
    assert [fn(np.ones(1))[0] for _ in range(3)] == [2.0, 2.0, 2.0]
    assert len(hist.seen) == 2 and w2.metrics("r")["r_samples"] == 2  # the cold first call is left out
    status: dict[str, dict[str, float]] = {
        "actor-0": {"reward_latency_samples": 5, "reward_latency_p50_seconds": 0.1, "reward_latency_p99_seconds": 0.3},
        "actor-1": {"reward_latency_samples": 5, "reward_latency_p50_seconds": 0.2, "reward_latency_p99_seconds": 0.9},
        "actor-2": {"reward_latency_samples": 0},
        "learner-0": {"reward_latency_samples": 9},
    }
    assert reward_latency(status) == (pytest.approx(0.15), 0.9, 2)


def test_adp_up_refuses_a_bad_actor_count_or_a_missing_gpu_before_starting_anything(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from cli.main import app

    runner = CliRunner()
    res = runner.invoke(app, ["up", "--actors", "lots", "--set", f'run.out_dir="{tmp_path}"'])
    assert res.exit_code == 2 and "--actors" in res.output
    if NO_GPU:
        res = runner.invoke(app, ["up", "--set", 'ppo.device="cuda"', "--set", f'run.out_dir="{tmp_path}"'])
        assert res.exit_code == 2 and "ppo.device" in res.output
    assert not any(tmp_path.iterdir())  # no run directory: nothing was started


# --- the learner benchmark's FLOP count --------------------------------------------------------------------------
def test_mlp_train_flops_by_hand_and_by_torch() -> None:
    """bench_learner's FLOPs per sample: by hand for a tiny net, and against torch's own count of the forward and
    backward matmuls (``FlopCounterMode``, an independent computation) for an MLP of the default hidden sizes on
    the actor's 420 inputs (the critic class: a plain MLP whose input needs no gradient)."""
    from torch.utils.flop_counter import FlopCounterMode

    from bench.bench_learner import mlp_train_flops
    from common.rl.networks import Critic

    # 4 -> 3 -> 2: layer 0 forward 2*4*3 + weight grad 2*4*3 (no input grad: data) = 48; layer 1: 3 * 2*3*2 = 36
    assert mlp_train_flops([4, 3, 2]) == 84
    net, batch = Critic(420, (512, 256, 128), "elu"), 64
    with FlopCounterMode(display=False) as counter:
        net(torch.randn(batch, 420)).sum().backward()
    assert counter.get_total_flops() == batch * mlp_train_flops([420, 512, 256, 128, 1])
