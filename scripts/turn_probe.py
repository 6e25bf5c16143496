"""Does a policy learn to turn once the yaw-rate command reaches it at a sane scale? (docs/learner.md (r))

From a checkpoint trained without turn commands (the yaw-rate input had a running std of 0), one ActorCore and one
LearnerCore in one process (lag 0, no network) train on turn commands only (the dataset's turn mode: v_x in
[0, 0.5], omega_z in [-1, 1]) for --steps env steps, with the run's config and ``--set`` overrides (e.g.
``ppo.obs_norm_known=false`` for running statistics, ``true`` for the pinned law). Every --every updates it
writes one JSON line: env steps, the slope of the measured yaw rate on the commanded one over the last chunk
(gyro z of the raw observations, which is the yaw rate while the pelvis is upright; 1 = tracks, 0 = ignores),
and the normalised value of a 0.5 rad/s command. At the end the deterministic policy holds (0, 0, +-0.5) for
8 s on 16 nominal envs (``adp eval track``'s cell): the mean yaw rate it reaches.

Usage: python scripts/turn_probe.py RUN/config.toml CKPT --steps 400000 --out probe.jsonl [--set k=v ...]
       python scripts/turn_probe.py plot OUT.png a.jsonl b.jsonl ...   (the slopes, mean of each 10-line bin)
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from common.config import Config, config_to_dict, load_config
from common.env import observations
from common.store.checkpoint import load_checkpoint, save_checkpoint
from services.actor.core import ActorCore
from services.eval.track import track_one
from services.learner.core import learner_for_task


def yaw_slope(obs: np.ndarray, cmd_col: int) -> float:
    """Least-squares slope of gyro z (column 2 of the newest frame) on the commanded yaw rate, [T, E, D] raw obs."""
    w_cmd = obs[..., cmd_col + 2].reshape(-1)
    gz = obs[..., 2].reshape(-1)
    var = float(np.var(w_cmd))
    return float(np.mean((w_cmd - w_cmd.mean()) * (gz - gz.mean())) / var) if var > 0 else float("nan")


def held_yaw_rate(cfg: Config, ckpt_path: str, command: tuple[float, float, float]) -> float:
    """Mean yaw rate of the deterministic policy holding ``command`` for 8 s (the first 1 s left out) on 16 nominal
    envs: ``adp eval track``'s cell, whose mean velocity pools the steps of envs not fallen yet."""
    cell = track_one(cfg, ckpt_path, command, randomise=False, envs=16, duration_s=8.0, settle_s=1.0, seed=7)
    return float(cell["mean_velocity"][2])


def plot(out: Path, files: list[Path]) -> None:
    """Yaw-rate slope against env steps, one line per probe (bins of 10 lines), and the held yaw rates."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from common.store.atomic import atomic_writer

    fig, ax = plt.subplots(figsize=(7, 4))
    for path in files:
        rows = [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]
        curve = [r for r in rows if "yaw_slope" in r]
        held = next((r["held_yaw_rate"] for r in rows if "held_yaw_rate" in r), None)
        x = np.array([r["env_steps"] for r in curve], np.float64)
        y = np.array([r["yaw_slope"] for r in curve], np.float64)
        n = len(y) // 10 * 10
        xb, yb = x[:n].reshape(-1, 10).mean(1), y[:n].reshape(-1, 10).mean(1)
        tag = f" (held at +-0.5 rad/s: {held['+0.5']:+.2f} / {held['-0.5']:+.2f})" if held else ""
        ax.plot(xb / 1e6, yb, marker="o", label=path.stem + tag)
    ax.axhline(1.0, color="grey", lw=0.8, ls="--")
    ax.axhline(0.0, color="grey", lw=0.8)
    ax.set_xlabel("env steps after the checkpoint (M)")
    ax.set_ylabel("slope of yaw rate on commanded yaw rate")
    ax.set_title("Turn commands only, from a checkpoint that never saw one")
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_writer(out) as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)


def main() -> None:
    import sys

    if len(sys.argv) > 2 and sys.argv[1] == "plot":
        plot(Path(sys.argv[2]), [Path(a) for a in sys.argv[3:]])
        return
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("config")
    ap.add_argument("checkpoint")
    ap.add_argument("--steps", type=int, default=400_000)
    ap.add_argument("--every", type=int, default=5, help="updates between two lines")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--lr", type=float, default=None, help="the actor lr from the start (default: the checkpoint's)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    sets = [
        "ppo.max_policy_lag=0",
        'env.command_mode_order=["turn", "stand", "walk", "lateral", "backward", "run"]',
        "env.command_modes_start=1",
        "env.command_curriculum_hold=1000000000",
        "run.eval_every_steps=0",
        *args.set,
    ]
    cfg = load_config(args.config, sets, stored=True)
    learner = learner_for_task(cfg, seed=0)
    learner.restore(load_checkpoint(args.checkpoint), restore_rng=False)
    if args.lr is not None:
        learner.ppo.set_learning_rate(args.lr)
    actor = ActorCore(cfg, "turn-probe", seed=0)
    cmd_col = [s for n, s, _ in observations.actor_obs_layout(learner.dims[2]) if n == "command"][0]
    probe = np.zeros((1, learner.dims[0]))
    probe[0, cmd_col + 2] = 0.5
    args.out.parent.mkdir(parents=True, exist_ok=True)
    steps, t0, i = 0, time.time(), 0
    try:
        actor.load_weights(learner.export_weights())
        with args.out.open("w") as f:
            while steps < args.steps:
                body = actor.rollout(cfg.env.rollout_steps)
                learner.submit(body)
                m = learner.update()
                actor.load_weights(learner.export_weights())
                steps += cfg.env.rollout_steps * actor.E
                i += 1
                if i % args.every == 0 or steps >= args.steps:
                    row = {
                        "env_steps": steps,
                        "wall_s": round(time.time() - t0, 1),
                        "yaw_slope": yaw_slope(np.asarray(body["obs"]), cmd_col),
                        "w05_normalised": float(learner.obs_norm.normalize(probe)[0, cmd_col + 2]),
                        "episode_len": float(m.get("episode/length", float("nan"))),
                        "kl": float(m.get("ppo/kl", float("nan"))),
                        "lr": float(m.get("ppo/learning_rate", float("nan"))),
                    }
                    f.write(json.dumps(row) + "\n")
                    f.flush()
    finally:
        actor.close()
    final = save_checkpoint(
        args.out.parent / f"{args.out.stem}-ckpt",
        learner.version,
        learner.checkpoint_payload(config=config_to_dict(cfg)),
        keep_last=1,
    )
    held = {f"{w:+.1f}": held_yaw_rate(cfg, str(final), (0.0, 0.0, w)) for w in (0.5, -0.5)}
    with args.out.open("a") as f:
        f.write(json.dumps({"env_steps": steps, "held_yaw_rate": held}) + "\n")
    print(json.dumps({"env_steps": steps, "held_yaw_rate": held}))


if __name__ == "__main__":
    main()
