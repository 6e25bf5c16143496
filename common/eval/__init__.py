"""Evaluation: push-recovery metrics, the protocol, and its figures."""
