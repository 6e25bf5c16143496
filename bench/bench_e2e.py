"""End-to-end training throughput against the machine's physics ceiling, measured in the same run (issue 11).

1. Ceiling: one raw ``mj_step`` process per core (``os.cpu_count()``), the project's G1 on the actor's workload
   (bench_actor.raw_mj_step), all at once; their summed mj_step/s divided by the substeps per control step is
   the most control steps/s this machine could simulate with nothing else running.
2. The embedded stack: ``adp up`` (router, dataset, actors, learner, and for ADP the discriminator trainer and a
   reward replica) for a fixed number of updates, in a temporary run directory. Its throughput is the env steps
   between the first and the last update over their wall time (start-up and the dataset build excluded), from
   the learner's own ``metrics.jsonl``.
3. The ceiling again, and the ratio  e2e env steps/s / mean ceiling control steps/s.

Also printed: the learner's update-time share (sum of ``perf/update_seconds`` over the same wall time), the PPO
precision the learner's probe chose, the mean policy lag.

Usage: python bench/bench_e2e.py [--updates 60] [--actors N] [--method adp] [--set section.key=value ...]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a file (python bench/x.py): make 'bench' importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.stack_run import ROOT, child_env, chunks_per_update, run_up, throughput  # noqa: E402


def raw_worker(seconds: float) -> None:
    """One core's raw mj_step/s on the actor workload, printed as JSON (run as a child process)."""
    from bench.bench_actor import env_action_scales, raw_mj_step
    from common.config import load_config
    from common.robot import model as robot_model
    from common.robot import names

    cfg = load_config()
    model = robot_model.load_model(cfg.robot)
    settled = robot_model.settle_standing(model)
    active = names.RobotIndex.from_model(model).group(cfg.env.active_joints)
    wall, cpu = raw_mj_step(
        model,
        settled,
        seconds,
        active=active,
        action_scales=env_action_scales(cfg, model),
        substeps=robot_model.substeps(cfg.robot),
    )
    print(json.dumps({"wall": wall, "cpu": cpu}))


def ceiling(procs: int, seconds: float) -> float:
    """Summed raw mj_step/s of ``procs`` concurrent processes (one per core)."""
    children = [
        subprocess.Popen(
            [sys.executable, "-m", "bench.bench_e2e", "--raw-worker", str(seconds)],
            cwd=ROOT,
            env=child_env(),
            stdout=subprocess.PIPE,
            text=True,
        )
        for _ in range(procs)
    ]
    total = 0.0
    for c in children:
        out, _ = c.communicate(timeout=seconds + 120)
        if c.returncode != 0:
            raise SystemExit(f"raw mj_step worker failed ({c.returncode})")
        total += float(json.loads(out.strip().splitlines()[-1])["wall"])
    return total


def run_stack(args: argparse.Namespace, out: Path) -> dict[str, float]:
    """Run ``adp up`` to a budget of ``args.updates`` updates; throughput from its metrics.jsonl."""
    from common.config import load_config

    cfg = load_config(None, list(args.set))
    n_actors = args.actors
    if n_actors is None:
        from cli.up_cmd import parse_actors

        n_actors = parse_actors(None, method=args.method, max_actors=cfg.stack.max_actors)
    steps_per_update = cfg.env.num_envs * cfg.env.rollout_steps * chunks_per_update(cfg, n_actors)
    res = run_up(
        out,
        total_steps=steps_per_update * (args.updates + args.skip),
        method=args.method,
        actors=n_actors,
        data_dir=args.data_dir,
        sets=args.set,
        timeout_s=args.timeout,
    )
    return throughput(res.rows, args.skip)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--raw-worker", type=float, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--updates", type=int, default=60, help="timed updates")
    ap.add_argument("--skip", type=int, default=5, help="updates left out at the start (warm-up)")
    ap.add_argument("--actors", type=int, default=None, help="actor processes (default: adp up's)")
    ap.add_argument("--method", default="adp")
    ap.add_argument("--raw-seconds", type=float, default=5.0)
    ap.add_argument("--data-dir", type=Path, default=ROOT / "datasets")
    ap.add_argument("--timeout", type=float, default=1800.0)
    ap.add_argument("--set", action="append", default=[], help="config override section.key=value")
    args = ap.parse_args()
    if args.raw_worker is not None:
        raw_worker(args.raw_worker)
        return
    from common.config import load_config
    from common.robot import model as robot_model

    substeps = robot_model.substeps(load_config().robot)
    cores = os.cpu_count() or 1
    before = ceiling(cores, args.raw_seconds) / substeps
    with tempfile.TemporaryDirectory(prefix="bench-e2e-") as tmp:
        t0 = time.time()
        res = run_stack(args, Path(tmp))
        wall = time.time() - t0
    after = ceiling(cores, args.raw_seconds) / substeps
    ceil = 0.5 * (before + after)
    print(
        f"physics ceiling: {cores} raw mj_step processes, {substeps} substeps/control step: "
        f"{before:,.0f} (before) / {after:,.0f} (after) control steps/s"
    )
    print(
        f"adp up ({args.method}, {res['updates']:.0f} timed updates, {wall:.0f} s in all): "
        f"{res['env_steps_per_s']:,.0f} env steps/s; learner update share {res['update_share']:.2f}; "
        f"PPO bf16 {res['bf16']:.0f}; mean policy lag {res['lag']:.2f}"
    )
    print(f"ratio e2e / ceiling: {res['env_steps_per_s'] / ceil:.3f}")


if __name__ == "__main__":
    main()
