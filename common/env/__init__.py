"""Batched MuJoCo G1 environments of the actor: commands, rewards, terminations, pushes, randomisation, features."""
