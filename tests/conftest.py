"""Shared pytest fixtures; each block is owned by the area named in its header comment."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest


# --- dataset (issue 3): one quick SRBD reference set per test session --------------------------------------------
@pytest.fixture(scope="session")
def quick_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Directory of a ``--quick`` dataset (6 SRBD solves, ~5-10 s), built once per session."""
    from common.config import DatasetConfig
    from common.reference.dataset import build_dataset

    out = tmp_path_factory.mktemp("quick_dataset")
    build_dataset(DatasetConfig(), out, quick=True, workers=2)
    return out


# --- transport security (issue 12): a TLS router with access control and the credentials to use it -------------
@pytest.fixture()
def secure_router(tmp_path: Path) -> Iterator[tuple[Any, Callable[..., Any]]]:
    """A secured embedded router on a free tls/127.0.0.1 port (fresh CA, one certificate per identity) and
    ``make_cfg(*overrides) -> Config`` whose transport points at it with those credentials: a
    ``ServiceRuntime(make_cfg(), role=R)`` presents role R's certificate, ``open_session(cfg.transport,
    identity="admin")`` is an operator. Under access control one session can play only one role, so tests where a
    side session stands in for several services keep the plain-TCP ``EmbeddedRouter()``."""
    from common.config import load_config
    from common.wire.security import make_credentials
    from common.wire.transport import EmbeddedRouter

    creds = make_credentials(tmp_path / "credentials")
    with EmbeddedRouter(credentials_dir=creds) as router:

        def make_cfg(*overrides: str) -> Any:
            return load_config(
                None, [f'transport.connect=["{router.endpoint}"]', f'transport.credentials_dir="{creds}"', *overrides]
            )

        yield router, make_cfg
