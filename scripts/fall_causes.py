"""Why a policy falls in training conditions: a diagnostic for the survival and push-recovery targets.

The training env (domain randomisation, observation noise, action delay, training pushes on their interval clock
at a fixed curriculum level, commands resampled from the first ``--modes`` modes of ``env.command_mode_order``),
the deterministic policy, ``--envs`` envs for ``--seconds``. Every fall is recorded with its cause (tilt, base
low, torso contact), the command at the time, how long ago the last push came and how big it was, and how long
ago the command changed. Run it with pushes on and off: the difference is what the pushes cost.

    python scripts/fall_causes.py CONFIG CHECKPOINT [--level 0.6] [--no-pushes] [--out FILE.md]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections import Counter
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a file: make the project importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.config import load_config  # noqa: E402
from common.env.env import G1Env  # noqa: E402
from common.store.atomic import atomic_write_text  # noqa: E402
from services.eval.rollout import load_policy  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", type=Path)
    ap.add_argument("checkpoint")
    ap.add_argument("--level", type=float, default=0.6, help="curriculum level (scales DR, noise, delay, pushes)")
    ap.add_argument("--no-pushes", action="store_true")
    ap.add_argument("--modes", type=int, default=2, help="command modes sampled (first N of env.command_mode_order)")
    ap.add_argument("--envs", type=int, default=64)
    ap.add_argument("--seconds", type=float, default=30.0, help="simulated seconds per env")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--push-window", type=float, default=1.5, help="a fall this soon after a push counts as its")
    ap.add_argument("--out", type=Path, default=None, help="also write the report (Markdown) here")
    a = ap.parse_args()
    cfg = load_config(a.config)
    if a.no_pushes:
        cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, push_dv_start=0.0, push_dv_end=0.0))
    env = G1Env(cfg, num_envs=a.envs, seed=a.seed, randomise=True)
    first = set(list(cfg.env.command_mode_order)[: a.modes])
    env.commands.active = np.array([m in first for m in env.command_modes])
    env.level = a.level
    act = load_policy(a.checkpoint, cfg, env.obs_dim, env.A)
    obs, _ = env.reset()
    E, dt = a.envs, env.dt
    last_cmd, since_cmd = env.commands.command.copy(), np.zeros(E, np.int64)
    falls: list[dict[str, float | str]] = []
    steps = int(round(a.seconds / dt))
    for _ in range(steps):
        age, dv = env.pushes.steps_since.copy() + 1, env.pushes.last_dv.copy()  # before a fall's reset forgets them
        r = env.step(act(obs))
        obs = r.obs
        d = env.diagnostics()
        cmd = d["command"]
        changed = np.any(cmd != last_cmd, axis=1)
        since_cmd = np.where(changed, 0, since_cmd + 1)
        last_cmd = cmd.copy()
        for e in np.flatnonzero(r.fell):
            cause = "torso contact" if d["torso_contact"][e] else ("base low" if d["base_low"][e] else "tilt")
            falls.append(
                {
                    "cause": cause,
                    "moving": float(np.linalg.norm(cmd[e]) > 0.1),
                    "push_age_s": float(age[e] * dt),
                    "push_dv": float(np.linalg.norm(dv[e, :2])),
                    "since_command_s": float(since_cmd[e] * dt),
                }
            )
        since_cmd[r.fell] = 0
    env.close()
    env_s = steps * E * dt
    after_push = [f for f in falls if float(f["push_age_s"]) < a.push_window]
    lines = [
        f"# Falls of `{a.checkpoint}`",
        "",
        f"Training env at curriculum level {a.level}, pushes {'off' if a.no_pushes else 'on'}, "
        f"{a.modes} command modes, {E} envs x {a.seconds:g} s = {env_s:.0f} env-seconds, deterministic policy.",
        "",
        f"- falls: **{len(falls)}**"
        + (f", one per **{env_s / len(falls):.1f} s** of env time" if falls else f" in {env_s:.0f} env-seconds"),
        f"- causes: {dict(Counter(str(f['cause']) for f in falls))}",
        f"- under a moving command: {sum(int(f['moving']) for f in falls)}, standing: "
        f"{sum(1 - int(f['moving']) for f in falls)}",
        f"- within {a.push_window:g} s of a push: {len(after_push)}"
        + (f" ({100 * len(after_push) / len(falls):.0f} %)" if falls else ""),
    ]
    if after_push:
        sizes = np.array([float(f["push_dv"]) for f in after_push])
        lines.append(
            f"- |dv| of those pushes: min {sizes.min():.2f}, quartiles {np.percentile(sizes, 25):.2f} / "
            f"{np.median(sizes):.2f} / {np.percentile(sizes, 75):.2f}, max {sizes.max():.2f} m/s"
        )
    if falls:
        sc = np.array([float(f["since_command_s"]) for f in falls])
        lines.append(f"- within 1 s of a command change: {int((sc < 1.0).sum())}")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out is not None:
        atomic_write_text(a.out, text)


if __name__ == "__main__":
    main()
