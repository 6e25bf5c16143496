"""Config presets of the embedded stack: a small, fast training setup for chaos runs and the stack's tests."""

from __future__ import annotations

# Few envs, short chunks, small networks: a stack that trains within seconds on 2 cores (overrides for load_config).
SMALL_TRAINING: tuple[str, ...] = (
    "env.num_envs=8",
    "env.rollout_steps=16",
    "ppo.actor_hidden=[64, 64]",
    "ppo.critic_hidden=[64, 64]",
    "ppo.num_epochs=2",
    "ppo.num_minibatches=2",
    "discriminator.hidden=[64, 64]",
    "discriminator.windows_per_update=256",
    "discriminator.min_policy_windows=128",
    "discriminator.batch_size=128",
)
