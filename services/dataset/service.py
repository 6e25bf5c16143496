"""The dataset service's zenoh loop: load (or build) D_dyn, answer ``dataset_query`` on ``adp/dataset/query``.

Follows the service contract of docs/CONTRIBUTING.md: ``run(cfg, rt, ...)`` blocks until ``rt.stop``.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from common import messages as _messages  # noqa: F401  (registers the schemas)
from common import transport as tp
from common.config import Config
from common.dataset import ReferenceDataset, build_dataset
from common.wire import Message, WireLimits
from services.dataset.core import DatasetServiceCore
from services.runtime import ServiceRuntime

log = logging.getLogger(__name__)


def load_or_build(cfg: Config, data_dir: str | Path, *, quick: bool = False) -> ReferenceDataset:
    """The dataset under ``data_dir/(quick|default)``, built there first when no manifest exists yet."""
    path = Path(data_dir) / ("quick" if quick else "default")
    if not (path / "manifest.json").is_file():
        from rich.progress import Progress

        log.info("no dataset at %s: building (%s)", path, "quick" if quick else "full grid")
        with Progress(transient=True) as bar:
            task = bar.add_task("SRBD TO solves", total=None)
            build_dataset(cfg.dataset, path, quick=quick,
                          on_done=lambda name, ok, _s: bar.update(task, advance=1, description=name))
    return ReferenceDataset(path)


def run(cfg: Config, rt: ServiceRuntime, *, data_dir: str | Path = "datasets", quick: bool = False,
        dataset: ReferenceDataset | None = None, **_: Any) -> None:
    """Serve windows, stats and manifest until ``rt.stop`` is set (``dataset`` skips the load, for tests)."""
    ds = dataset if dataset is not None else load_or_build(cfg, data_dir, quick=quick)
    core = DatasetServiceCore(ds, max_batch=cfg.dataset.max_batch, seed=cfg.run.seed)
    limits = WireLimits.from_config(cfg.transport)

    def handle(req: Message) -> tuple[str, dict[str, Any]]:
        return core.handle(req.body)

    served = tp.MessageQueryable(rt.session, tp.DATASET_QUERY, handle, expect="dataset_query", limits=limits,
                                 name=f"dataset:{rt.id}")
    rt.add_metrics(lambda: {**core.metrics(), **{f"queries_{k}": v for k, v in served.stats().items()}})
    rt.version = 1
    log.info("%s: serving dataset %s (%d windows, K=%d)", rt.id, ds.id, len(ds.windows), ds.K)
    try:
        rt.stop.wait()
    finally:
        served.close()
