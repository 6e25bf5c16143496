"""Files on disk: atomic writes and checkpoints (no pickle)."""
