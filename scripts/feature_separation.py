"""Which dynamics features tell a policy's windows from the reference (docs/learner.md (c))?

Per feature component, the AUC of reference against policy values pooled over the K frames (0.5: the feature alone
cannot tell them apart; 0 or 1: it can), with both sides' mean and spread. Policy: a checkpoint's deterministic
actor, commands from the stand and walk modes, randomisation at level 0.5, no pushes, 32 envs x 400 steps;
reference: the dataset's windows in the walk box.

    python scripts/feature_separation.py CONFIG CHECKPOINT [DATASET_DIR]
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.config import load_config  # noqa: E402
from common.env.env import G1Env  # noqa: E402
from common.eval.metrics import roc_auc  # noqa: E402
from common.prior import features  # noqa: E402
from common.reference.dataset import ReferenceDataset  # noqa: E402
from services.eval.rollout import load_policy  # noqa: E402

ENVS, STEPS, SAMPLES = 32, 400, 20000


def policy_windows(config: str, checkpoint: str) -> np.ndarray:
    """[N, K*F] full windows of the checkpoint's deterministic policy (stand / walk commands, level 0.5)."""
    cfg = load_config(config)
    cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, push_dv_start=0.0, push_dv_end=0.0))
    env = G1Env(cfg, num_envs=ENVS, seed=5, randomise=True)
    env.level = 0.5
    env.commands.active = np.array([m in ("stand", "walk") for m in env.command_modes])
    env.reset()
    act = load_policy(checkpoint, cfg, env.obs_dim, env.A)
    obs, _ = env.observe()
    out = []
    try:
        for _ in range(STEPS):
            full = env.episode_step >= env.K - 1  # the window after this step holds K frames of one episode
            r = env.step(act(obs))
            obs = r.obs
            out.append(r.window[full & ~r.done])
    finally:
        env.close()
    return np.concatenate(out)


def main() -> None:
    if len(sys.argv) < 3:
        raise SystemExit(__doc__)
    pol = policy_windows(sys.argv[1], sys.argv[2])
    ds = ReferenceDataset(sys.argv[3] if len(sys.argv) > 3 else ROOT / "datasets" / "default")
    ref = ds.windows[ds.select(np.array([0.0, -0.15, 0.0]), np.array([1.1, 0.15, 0.0]))]
    F = features.XI_DIM
    rng = np.random.default_rng(0)
    P, R = (x.reshape(-1, F) for x in (pol, ref))  # frames pooled: [N*K, F]
    P = P[rng.choice(len(P), min(len(P), SAMPLES), replace=False)]
    R = R[rng.choice(len(R), min(len(R), SAMPLES), replace=False)]
    print(f"policy windows {len(pol)}, reference windows in the walk box {len(ref)}")
    print("| feature | AUC | reference mean | reference sd | policy mean | policy sd |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, sl in features.XI_LAYOUT.items():
        for j in range(sl.start, sl.stop):
            r, p = R[:, j], P[:, j]
            print(
                f"| {name}[{j - sl.start}] | {roc_auc(r, p):.3f} | {r.mean():+.3f} | {r.std():.3f} "
                f"| {p.mean():+.3f} | {p.std():.3f} |"
            )


if __name__ == "__main__":
    main()
