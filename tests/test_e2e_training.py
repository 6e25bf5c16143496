"""End-to-end training over the real embedded router, for ``vanilla`` and ``adp`` (issue 6 item 8).

``services.stack.supervisor.EmbeddedStack`` (what ``adp up`` runs) starts the in-process zenoh router and every
service as its own ``adp serve`` process: dataset (the session's quick dataset), one actor, the learner and, for
ADP, one discriminator trainer and one reward replica. The learner stops itself once ``run.total_steps`` env steps
are consumed; the test then reads what the run left on disk: ``metrics.jsonl`` (one line per update: finite
losses, the method on every line, increasing policy versions, r^D present under ADP) and the final checkpoint
(``torch.load(weights_only=True)`` through ``common.store.checkpoint.load_checkpoint``: method, version, and under ADP a
reference to the discriminator trainer's own checkpoint). Stack control (status, killing an actor, scaling) is
tests/test_stack.py; this file is about training correctness of both methods.

Everything waits on events (the learner's process exit, with the dataset / discriminator processes watched for an
early death), with generous timeouts: the 2-core CI machine is shared.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from pathlib import Path
from typing import Any

import pytest
import torch

from common import methods
from common.config import load_config
from common.store.checkpoint import list_checkpoints, load_checkpoint
from common.wire.transport import free_port
from services.stack.supervisor import EmbeddedStack

WAIT_S = 300.0  # process start-up (torch + mujoco imports, 4-5 processes on 2 cores) dominates
T, E, ITERS = 16, 4, 4  # one chunk = T * E = 64 env steps = one update (chunks_per_update 1)
LOSSES = ("ppo/surrogate", "ppo/value", "ppo/entropy", "ppo/kl", "ppo/grad_norm", "reward/total")


def _config(method: str, endpoint: str, out_dir: Path) -> Any:
    return load_config(
        overrides=[
            f'ppo.method="{method}"',
            f'transport.connect=["{endpoint}"]',
            f'run.out_dir="{out_dir}"',
            f"run.total_steps={ITERS * T * E}",
            f"env.num_envs={E}",
            f"env.rollout_steps={T}",
            "ppo.actor_hidden=[32, 32]",
            "ppo.critic_hidden=[32, 32]",
            "ppo.num_minibatches=2",
            "ppo.num_epochs=2",
            "ppo.checkpoint_every=2",
            "ppo.republish_s=0.5",
            # a small D that trains inside the run: 64 valid windows per chunk once the episodes are K steps old
            "discriminator.hidden=[32, 32]",
            "discriminator.batch_size=64",
            "discriminator.min_policy_windows=64",
            "discriminator.windows_per_update=64",
            "discriminator.updates_per_round=1",
            "discriminator.reference_cache=4096",
            "discriminator.reference_chunk=2048",
        ]
    )


def _log_tail(run_dir: Path, n: int = 3000) -> str:
    out = []
    for p in sorted((run_dir / "logs").glob("*.log")):
        out.append(f"--- {p.name}\n{p.read_text(errors='replace')[-n:]}")
    return "\n".join(out)


def _run_stack(method: str, data_dir: Path, run_dir: Path) -> int:
    """Start the stack, wait until the learner exits (its step budget spent), stop everything; the learner's rc."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = _config(method, endpoint, run_dir.parent)
    stack = EmbeddedStack(
        cfg,
        run_dir,
        endpoint=endpoint,
        actors=1,
        reward_replicas=1,
        data_dir=data_dir,
        quick_dataset=True,
        metrics_ports=False,
    )  # the method's processes (common/methods.py)
    stack.start()
    try:
        deadline = time.monotonic() + WAIT_S
        while (rc := stack.learner_done()) is None:
            dead = {
                c.id: c.proc.returncode
                for c in stack.children
                if c.role in ("dataset", "disc_trainer", "reward", "actor") and not c.running
            }
            assert not dead, f"{method}: {dead} exited before the learner finished\n{_log_tail(run_dir)}"
            assert time.monotonic() < deadline, f"{method}: learner not done after {WAIT_S} s\n{_log_tail(run_dir)}"
            time.sleep(0.2)  # polling the process table: the event waited on is the learner's exit
    finally:
        stack.stop(grace_s=30.0)
    return rc


@pytest.fixture(scope="module")
def data_dir(quick_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A dataset cache as the dataset service expects it: ``<data_dir>/quick`` (services/dataset/service.py)."""
    d = tmp_path_factory.mktemp("datasets")
    shutil.copytree(quick_dataset, d / "quick")
    return d


@pytest.mark.parametrize("method", ["vanilla", "adp"])
def test_stack_trains_a_few_iterations(method: str, data_dir: Path, tmp_path: Path) -> None:
    run_dir = tmp_path / f"run-{method}"
    rc = _run_stack(method, data_dir, run_dir)
    assert rc == 0, f"{method}: learner exited with {rc}\n{_log_tail(run_dir)}"

    # metrics.jsonl: one line per update, versions 1..N (at least ITERS: the actor may send one more chunk while
    # the learner finishes), finite losses, the method on every line
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    iters = [r["iteration"] for r in rows]
    assert len(rows) >= ITERS and iters == list(range(1, len(rows) + 1)), iters
    assert [r["learner/version"] for r in rows] == iters
    for r in rows:
        assert r["method"] == method and r[f"method/{method}"] == 1.0
        for k in LOSSES:
            assert r[k] is not None and math.isfinite(r[k]), f"{method} iteration {r['iteration']}: {k} = {r[k]}"
        assert r["ppo/minibatch_updates"] > 0 and r["ppo/nonfinite_skipped"] == 0
        assert r["learner/batch_steps"] == T * E
    assert rows[-1]["learner/env_steps_total"] >= ITERS * T * E
    spec = methods.spec(method)
    if spec.has_discriminator:  # r^D from the reward replica reached the learner and entered eq. 1
        assert all(r["reward/r_D"] is not None and r["reward/r_D"] != 0.0 for r in rows)
    else:  # vanilla: no prior term at all
        assert all(r["reward/r_D"] == 0.0 for r in rows)

    # checkpoints: every 2 versions and the final one; weights_only-loadable, method and version recorded
    ckpts = list_checkpoints(run_dir / "checkpoints")
    assert ckpts and ckpts[-1].name == f"ckpt_{len(rows):06d}.pt", [p.name for p in ckpts]
    raw = torch.load(ckpts[-1], map_location="cpu", weights_only=True)  # no pickle: plain tensors / primitives
    assert raw["payload"]["method"] == method
    payload = load_checkpoint(ckpts[-1])  # also checks the format and the digest
    assert payload["method"] == method and payload["learner"]["method"] == method
    assert payload["version"] == payload["iteration"] == len(rows)
    assert payload["config"]["ppo"]["method"] == method
    ref = payload["discriminator_ref"]
    if spec.has_discriminator:  # the trainer wrote its own atomic checkpoint and the learner points at it
        assert ref is not None and Path(ref).is_file(), ref
        disc = load_checkpoint(ref)
        # D trained inside the run: the first two chunks' valid windows (4 x 9 + 4 x 16 = 100 >= 64) trigger a
        # round before the actor can roll out the fourth chunk, let alone before the learner's final checkpoint
        assert disc["iteration"] >= 1, disc["iteration"]
    else:
        assert ref is None
