"""Reinforcement learning maths: asymmetric PPO, the networks and normalisers, reward composition."""
