"""Offline discriminator probe (docs/learner.md, pathology (c)): how fast D makes r^D vanish, per D setting.

D is trained on the reference windows of a dataset directory against windows of a random policy (sigma = 0.5,
the initial policy's exploration) on the G1, with the trainer's own update; every ``--every`` D steps the median
r^D of the policy windows and the separation AUC are recorded. One line per setting in a PNG.

    python scripts/disc_probe.py --dataset datasets/default --out disc_probe.png [--steps 300]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.config import load_config  # noqa: E402
from common.env.env import G1Env  # noqa: E402
from common.prior.discriminator import DiscriminatorTrainer  # noqa: E402
from common.reference.dataset import ReferenceDataset  # noqa: E402
from common.store.atomic import atomic_writer  # noqa: E402

SETTINGS: dict[str, dict[str, float]] = {
    "before (lr 1e-4, gp 5, L2 1e-4, no noise)": {
        "lr": 1e-4,
        "lambda_gp": 5.0,
        "weight_decay": 1e-4,
        "head_weight_decay": 1e-4,
        "input_noise": 0.0,
    },
    "defaults (lr 5e-5, gp 10, L2 1e-3, head 0.1, noise 0.05)": {},
    "defaults + lr 1e-5": {"lr": 1e-5},
    "defaults + gp 50": {"lambda_gp": 50.0},
    "defaults + noise 0.5": {"input_noise": 0.5},
}


def policy_windows(n_envs: int, steps: int, sigma: float) -> np.ndarray:
    cfg = load_config()
    env = G1Env(cfg, num_envs=n_envs, seed=3)
    rng = np.random.default_rng(0)
    out = []
    try:
        for _ in range(steps):
            r = env.step(rng.normal(0.0, sigma, (n_envs, env.A)))
            out.append(r.window[env.episode_step >= env.K])  # full windows only, as D trains on
    finally:
        env.close()
    return np.concatenate(out).astype(np.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, default=ROOT / "datasets" / "default")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--every", type=int, default=25)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config()
    ds = ReferenceDataset(args.dataset)
    pol = policy_windows(64, 400, 0.5)
    print(f"reference windows {ds.windows.shape}, policy windows {pol.shape}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 4.5))
    for name, over in SETTINGS.items():
        dc = dataclasses.replace(cfg.discriminator, **over)  # type: ignore[arg-type]
        tr = DiscriminatorTrainer(dc, ds.stats.mean, ds.stats.std, seed=0)
        rng = np.random.default_rng(0)
        xs, r_med, aucs = [], [], []
        for s in range(1, args.steps + 1):
            m = tr.update(
                ds.windows[rng.integers(0, len(ds.windows), dc.batch_size)],
                pol[rng.integers(0, len(pol), dc.batch_size)],
            )
            if s % args.every == 0:
                xs.append(s)
                r_med.append(float(np.median(tr.reward(pol[:5000]))))
                aucs.append(m["disc/auc"])
        print(f"{name}: median r_D {[round(v, 3) for v in r_med]}, AUC {[round(v, 3) for v in aucs]}")
        a1.plot(xs, r_med, label=name)
        a2.plot(xs, aucs, label=name)
    a1.set_title("median r^D of random-policy windows")
    a2.set_title("separation AUC (reference vs policy)")
    for a in (a1, a2):
        a.set_xlabel("D steps (batch 512 + 512)")
        a.grid(alpha=0.3)
    a1.legend(fontsize=8)
    fig.tight_layout()
    with atomic_writer(args.out) as f:
        fig.savefig(f, format="png", dpi=90)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
