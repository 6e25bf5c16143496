"""Keep a long run in git, small: its newest checkpoints, config, summary, curves and compressed metrics.

    python scripts/snapshot_run.py save RUN_DIR results/NAME     # copy what a resume needs into the repo
    python scripts/snapshot_run.py restore results/NAME RUN_DIR  # make a run directory `adp up --resume` takes

``save`` copies ``config.toml``, ``summary.md``, ``learning_curves.png``, ``eval_progress/`` (``adp eval progress``),
the newest *valid* learner checkpoint
(``checkpoints/``) and discriminator checkpoint (``disc/``), and ``metrics.jsonl`` and ``disc/metrics.jsonl``
gzip-compressed (the plain file passes 10 MB after a few thousand updates); older checkpoints and logs stay out
(git keeps every version of every file). Every file is written atomically. ``restore`` does the reverse, so the
next session continues with ``adp up --resume RUN_DIR`` from the last committed state.
"""

from __future__ import annotations

import argparse
import gzip
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.store.atomic import atomic_writer  # noqa: E402
from common.store.checkpoint import load_latest  # noqa: E402

PLAIN = ("config.toml", "summary.md", "learning_curves.png")
TREES = ("eval_progress",)  # `adp eval progress` output: small files, and what its watcher resumes from
CKPT_DIRS = ("checkpoints", "disc")
METRICS = ("metrics.jsonl", "disc/metrics.jsonl")
LIMIT = 10 * 1024 * 1024


def _copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    with src.open("rb") as f, atomic_writer(dst) as g:
        shutil.copyfileobj(f, g)


def _copy_trees(src: Path, dst: Path) -> None:
    """Every file of the TREES directories, except a watcher's working copies (``.work``)."""
    for tree in TREES:
        for p in sorted((src / tree).rglob("*")) if (src / tree).is_dir() else []:
            rel = p.relative_to(src)
            if p.is_file() and ".work" not in rel.parts:
                _copy(p, dst / rel)


def save(run: Path, dest: Path) -> None:
    dest.mkdir(parents=True, exist_ok=True)
    for name in PLAIN:
        if (run / name).is_file():
            _copy(run / name, dest / name)
    for sub in CKPT_DIRS:
        found = load_latest(run / sub) if (run / sub).is_dir() else None
        if found is None:
            continue
        path, _ = found
        for old in (dest / sub).glob("*.pt") if (dest / sub).is_dir() else []:
            if old.name != path.name:
                old.unlink()
        _copy(path, dest / sub / path.name)
    _copy_trees(run, dest)
    for log in METRICS:  # the learner's per-update rows, the discriminator trainer's per-round rows
        if (run / log).is_file():
            (dest / log).parent.mkdir(parents=True, exist_ok=True)
            with (run / log).open("rb") as f, atomic_writer(dest / f"{log}.gz") as g:
                with gzip.GzipFile(fileobj=g, mode="wb", mtime=0) as z:
                    shutil.copyfileobj(f, z)
    for p in dest.rglob("*"):
        if p.is_file():
            size = p.stat().st_size
            flag = "  OVER 10 MB" if size > LIMIT else ""
            print(f"{p.relative_to(dest)}: {size / 1e6:.2f} MB{flag}")


def restore(src: Path, run: Path) -> None:
    run.mkdir(parents=True, exist_ok=True)
    for name in PLAIN:
        if (src / name).is_file():
            _copy(src / name, run / name)
    for sub in CKPT_DIRS:
        for p in sorted((src / sub).glob("*.pt")) if (src / sub).is_dir() else []:
            _copy(p, run / sub / p.name)
    _copy_trees(src, run)
    for log in METRICS:
        if (src / f"{log}.gz").is_file():
            (run / log).parent.mkdir(parents=True, exist_ok=True)
            with gzip.open(src / f"{log}.gz", "rb") as z, atomic_writer(run / log) as g:
                shutil.copyfileobj(z, g)
    print(f"restored {src} -> {run}; continue with: adp up --resume {run}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("action", choices=("save", "restore"))
    ap.add_argument("src", type=Path)
    ap.add_argument("dst", type=Path)
    a = ap.parse_args()
    (save if a.action == "save" else restore)(a.src, a.dst)


if __name__ == "__main__":
    main()
