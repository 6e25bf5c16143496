"""Does the dynamics prior pay for a turn? (docs/learner.md (u))

A trained policy under a held turn command (v_x, 0, omega_cmd), plus the open-loop hip-yaw swing of
scripts/turn_openloop.py (left += d cos 2 pi phase, right -= d cos 2 pi phase), which makes the robot turn
without the policy having learned it. For each swing size d, over 16 nominal envs and 8 s (the first second
left out): the mean yaw rate, the weighted yaw-rate tracking term of r^G, and r^D = c_D max(0, 1 - (D - 1)^2 / 4)
of the run's discriminator checkpoint on the same windows (the features D sees carry the command and the yaw
rate). If r^D falls as the robot turns toward the command, the prior pays against the turn. An env that falls
leaves the averages (its reset draws a new command). The last column is the same yaw kernel on the yaw rate
averaged over --smooth-s (the command curriculum's smoothing): what the term would pay if the gait's own yaw
sway did not count as an error, and the check that the instantaneous kernel recomputed here is the env's term.

Usage: python scripts/turn_prior_probe.py RUN/config.toml POLICY_CKPT DISC_CKPT [--vx 0.25] [--omega 0.5]
"""

from __future__ import annotations

import argparse

import numpy as np
from turn_openloop import swing_setup  # scripts/ is on sys.path when this file is run

from common.config import Config, load_config
from common.env.curriculum import ema_alpha
from common.prior.discriminator import Discriminator
from common.store.checkpoint import load_checkpoint


def load_discriminator(path: str, cfg: Config) -> Discriminator:
    """D_phi from a discriminator trainer's checkpoint (its trainer state's 'disc' entry; verified, weights only)."""
    state = load_checkpoint(path)["trainer"]["disc"]
    mean, std = state["mean"].numpy(), state["std"].numpy()
    mask = np.zeros(mean.shape[0], bool)
    mask[state["keep"].numpy()] = True
    layers = sorted(
        (k for k in state if k.startswith("net.") and k.endswith(".weight")), key=lambda k: int(k.split(".")[1])
    )
    hidden = tuple(int(state[k].shape[0]) for k in layers[:-1])
    dc = cfg.discriminator
    disc = Discriminator(
        mean, std, hidden=hidden, activation=dc.activation, mask=mask, std_floor=0.0, input_clip=dc.input_clip
    )
    disc.load_state_dict(state)
    return disc.eval()


def yaw_kernel(yaw_rate: np.ndarray, omega_cmd: float, cfg: Config) -> np.ndarray:
    """The weighted yaw-rate tracking term, w exp(-(omega - omega_cmd)^2 / sigma) (common/env/rewards.py)."""
    return cfg.env.tracking_ang_vel * np.exp(-np.square(yaw_rate - omega_cmd) / cfg.env.tracking_sigma)


def run(
    cfg: Config, ckpt: str, disc: Discriminator, command: np.ndarray, d: float, smooth_s: float, envs: int = 16
) -> dict[str, float]:
    env, act, left, right, clock, obs = swing_setup(cfg, ckpt, envs, command)
    alpha = ema_alpha(env.dt, smooth_s)
    try:
        yaw, track, r_d, again, smooth, falls = [], [], [], [], [], 0
        ys = None
        alive = np.ones(envs, bool)  # not fallen yet: a reset env gets a random command and a short window
        for k in range(400):
            a = act(obs).copy()
            a[:, left] += d * obs[:, clock + 1]
            a[:, right] -= d * obs[:, clock + 1]
            r = env.step(a)
            obs, falls = r.obs, falls + int(r.fell.sum())
            live = alive & ~r.done  # this step's window and rates belong to the held command
            y = env.diagnostics()["yaw_rate"]
            ys = y.copy() if ys is None else ys + alpha * (y - ys)  # y_s <- y_s + alpha (y - y_s)
            if k >= 50 and live.any():  # after the first second: the turn is under way, K real frames per window
                yaw.append(float(y[live].mean()))
                track.append(float(r.reward_terms["task/tracking_ang_vel"][live].mean()))
                again.append(float(yaw_kernel(y[live], command[2], cfg).mean()))
                smooth.append(float(yaw_kernel(ys[live], command[2], cfg).mean()))
                r_d.append(float(disc.reward(r.window[live], cfg.discriminator.reward_scale).mean()))
            alive &= ~r.done
        means = {"yaw_rate": yaw, "tracking_ang_vel": track, "r_D": r_d, "recomputed": again, "smoothed": smooth}
        return {**{k: float(np.mean(v)) for k, v in means.items()}, "falls": float(falls)}
    finally:
        env.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("checkpoint")
    ap.add_argument("disc_checkpoint")
    ap.add_argument("--vx", type=float, default=0.25)
    ap.add_argument("--omega", type=float, default=0.5)
    ap.add_argument("--sizes", type=float, nargs="*", default=[-0.5, 0.0, 0.25, 0.5, 1.0])
    ap.add_argument("--smooth-s", type=float, default=0.5, help="time constant of the smoothed yaw rate, s")
    args = ap.parse_args()
    cfg = load_config(args.config, stored=True)
    disc = load_discriminator(args.disc_checkpoint, cfg)
    command = np.array([args.vx, 0.0, args.omega])
    print(f"command {command.tolist()}; 16 nominal envs x 8 s, first 1 s left out")
    print(
        "| swing d | yaw rate (rad/s) | tracking_ang_vel (weighted, per step) | r^D | falls "
        f"| the yaw kernel on the {args.smooth_s:g} s average |"
    )
    print("|---:|---:|---:|---:|---:|---:|")
    for d in args.sizes:
        m = run(cfg, args.checkpoint, disc, command, d, args.smooth_s)
        if abs(m["recomputed"] - m["tracking_ang_vel"]) > 1e-6:
            raise SystemExit(f"the recomputed yaw term {m['recomputed']} is not the env's {m['tracking_ang_vel']}")
        row = f"| {d:+.2f} | {m['yaw_rate']:+.3f} | {m['tracking_ang_vel']:.3f} | {m['r_D']:.3f} | {m['falls']:.0f} "
        print(row + f"| {m['smoothed']:.3f} |", flush=True)


if __name__ == "__main__":
    main()
