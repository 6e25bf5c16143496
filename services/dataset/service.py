"""The dataset service's zenoh loop: load (or build) D_dyn, answer ``dataset_query`` on ``adp/dataset/query``.

Follows the service contract of docs/CONTRIBUTING.md: ``run(cfg, rt, ...)`` blocks until ``rt.stop``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import threading
from pathlib import Path
from typing import Any

from common import methods
from common.config import Config, DatasetConfig
from common.reference.dataset import (
    FORMAT_VERSION,
    DatasetError,
    ReferenceDataset,
    build_dataset,
    build_fingerprint,
    build_mismatch,
    config_from_manifest,
)
from common.reference.dataset_worker import BuildCancelled
from common.wire import transport as tp
from common.wire import zenoh_wrappers as zw
from common.wire.codec import Message, WireLimits
from services.dataset.core import DatasetServiceCore, KinematicSidecar
from services.runtime import ServiceRuntime

log = logging.getLogger(__name__)


def dataset_path(cfg: Config, data_dir: str | Path, *, quick: bool = False) -> Path:
    """``data_dir/(quick|default)`` at the default dataset keys; ``-K<K>`` appended for another window K (the
    window-length ablation), and ``-<fingerprint>`` when any other key that shapes a build differs from its
    default (``dataset.stand_steps``, a gait, a command grid, a cost weight), so a changed key never serves the
    cache that another config built."""
    name = "quick" if quick else "default"
    d, default = cfg.dataset, DatasetConfig()
    if d.window != default.window:
        name += f"-K{d.window}"
    if build_fingerprint(dataclasses.replace(d, window=default.window)) != build_fingerprint(default):
        name += f"-{build_fingerprint(d)}"
    return Path(data_dir) / name


def _stale_format(manifest_path: Path) -> bool:
    """A manifest of another format version (an older feature timing): a derived cache, rebuilt in place."""
    try:
        man = json.loads(manifest_path.read_text())
        return isinstance(man, dict) and man.get("format_version") != FORMAT_VERSION
    except (OSError, ValueError, RecursionError):
        return False  # unreadable: let ReferenceDataset raise its clear error


def _move_to_own_name(path: Path, cfg: Config, *, quick: bool) -> None:
    """A cache at ``path`` built by other dataset keys moves to the name its own keys give, when that name is
    free: a default changed since it was built (session 13: ``dataset.stand_steps``), so ``datasets/default``
    holds the old default's build. It stays valid under its own name and nothing is deleted; the caller then
    builds at ``path``. Unreadable or same-keyed caches stay where they are (the checks below report them)."""
    manifest = path / "manifest.json"
    if not manifest.is_file() or _stale_format(manifest):
        return
    try:
        man = json.loads(manifest.read_text())
        if not build_mismatch(man, cfg.dataset):
            return
        own = dataclasses.replace(cfg, dataset=config_from_manifest(man))
    except (OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError):
        return
    target = dataset_path(own, path.parent, quick=quick)
    if target == path or target.exists():
        return
    path.rename(target)
    log.warning("dataset at %s was built with other dataset keys (a default changed since?): moved to %s", path, target)


def load_or_build(
    cfg: Config, data_dir: str | Path, *, quick: bool = False, stop: threading.Event | None = None, build: bool = True
) -> ReferenceDataset:
    """The dataset under ``dataset_path(cfg, data_dir)``, built there first when no manifest exists yet (or the
    manifest is of an older format version, e.g. v1's feature timing).

    A cached dataset whose window K differs from ``dataset.window`` is refused (the actors window with
    ``dataset.window``, so D would see two window sizes). ``stop`` cancels a build (``BuildCancelled``).
    ``build=False`` serves a prebuilt directory only (a machine without CasADi, e.g. the GPU box of
    scripts/device/): a missing or stale-format one is a DatasetError naming the path, nothing is built."""
    path = dataset_path(cfg, data_dir, quick=quick)
    manifest = path / "manifest.json"
    if build:
        _move_to_own_name(path, cfg, quick=quick)
    if not build and (not manifest.is_file() or _stale_format(manifest)):
        raise DatasetError(manifest, "no prebuilt dataset of this format here (--no-build: nothing is built)", path)
    if manifest.is_file() and _stale_format(manifest):
        log.warning("dataset at %s has an old format version: rebuilding it (format v%d)", path, FORMAT_VERSION)
        manifest.unlink()  # first: a directory without a manifest is incomplete, whatever happens next
    if not manifest.is_file():
        from rich.progress import Progress

        log.info("no dataset at %s: building (%s, K=%d)", path, "quick" if quick else "full grid", cfg.dataset.window)
        with Progress(transient=True) as bar:
            task = bar.add_task("SRBD TO solves", total=None)
            build_dataset(
                cfg.dataset,
                path,
                quick=quick,
                stop=stop,
                on_done=lambda name, ok, _s: bar.update(task, advance=1, description=name),
            )
    ds = ReferenceDataset(path)
    if ds.K != cfg.dataset.window:
        raise ValueError(
            f"dataset.window: the dataset at {path} has K={ds.K}, the config says "
            f"{cfg.dataset.window} (remove {path} to rebuild it)"
        )
    changed = build_mismatch(ds.manifest, cfg.dataset)  # dt among them: the knot spacing is a build key
    if changed:  # built by another config (e.g. `adp dataset build --out` into this directory)
        raise ValueError(
            f"dataset: the dataset at {path} was built with other values of {', '.join(changed)} than the "
            f"config's (remove {path} to rebuild it)"
        )
    return ds


def run(
    cfg: Config,
    rt: ServiceRuntime,
    *,
    data_dir: str | Path = "datasets",
    quick: bool = False,
    dataset: ReferenceDataset | None = None,
    build: bool = True,
    **_: Any,
) -> None:
    """Serve windows, stats, manifest and clusters until ``rt.stop`` is set (``dataset`` skips the load, for tests).

    The dataset parts the configured method needs (``common.methods.dataset_parts_for``: the kinematic windows
    of AMP or ``discriminator.input='kinematic'``, the clusters of the Dynamics Reward baseline) are prepared at
    once, so they are ready when the trainer or the actors ask; the others are built on first use.
    A stop during the dataset build (SIGTERM) cancels it: children ended, scratch removed, and ``run`` returns."""
    try:
        ds = dataset if dataset is not None else load_or_build(cfg, data_dir, quick=quick, stop=rt.stop, build=build)
    except BuildCancelled as e:
        log.info("%s: %s", rt.id, e)
        return
    except DatasetError as e:  # a corrupt cached dataset: one clear line (file + fix), non-zero exit, no traceback
        raise SystemExit(f"{rt.id}: cannot serve the dataset: {e}") from None
    core = DatasetServiceCore(
        ds, max_batch=cfg.dataset.max_batch, seed=cfg.run.seed, kinematic=KinematicSidecar(ds.path)
    )
    core.prepare(methods.dataset_parts_for(cfg))
    limits = WireLimits.from_config(cfg.transport)

    def handle(req: Message) -> tuple[str, dict[str, Any]]:
        return core.handle(req.body)

    served = zw.MessageQueryable(
        rt.session,
        tp.DATASET_QUERY,
        handle,
        expect="dataset_query",
        limits=limits,
        name=f"dataset:{rt.id}",
        rejections=rt.rejections,
    )
    rt.add_metrics(lambda: {**core.metrics(), **{f"queries_{k}": v for k, v in served.stats().items()}})
    rt.version = 1
    log.info("%s: serving dataset %s (%d windows, K=%d)", rt.id, ds.id, len(ds.windows), ds.K)
    try:
        rt.stop.wait()
    finally:
        served.close()
