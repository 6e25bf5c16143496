"""The generated blocks of the docs: tables whose single source is code, written into the pages by ``adp docs``
(or ``python -m common.docgen``), checked by ``tests/test_docs.py`` (``adp docs --check`` says the same).

A page keeps its hand-written prose; a generated block sits between the marker lines

    <!-- BEGIN GENERATED <name>: ... -->
    <!-- END GENERATED <name> -->

and only what lies between them is rewritten. Output is deterministic (a function of the code alone), so a page
that differs from its regeneration is stale.
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Callable, Mapping
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _schemas() -> str:
    from common.wire.codec import schema_table
    from common.wire.messages import REGISTRY

    return schema_table(REGISTRY.values())


def _methods() -> str:
    from common.methods import markdown_table

    return markdown_table()


# page (relative to the repository root) -> block name -> generator
PAGES: Mapping[str, Mapping[str, Callable[[], str]]] = {
    "docs/transport.md": {"schemas": _schemas},
    "docs/architecture.md": {"methods": _methods},
}


def render(text: str, blocks: Mapping[str, Callable[[], str]], *, page: str = "page") -> str:
    """``text`` with every block of ``blocks`` regenerated; ValueError when a block's markers are missing."""
    for name, make in blocks.items():
        begin = re.search(rf"^<!-- BEGIN GENERATED {re.escape(name)}\b[^\n]*-->\n", text, re.M)
        end = re.search(rf"^<!-- END GENERATED {re.escape(name)} -->$", text, re.M)
        if begin is None or end is None or end.start() < begin.end():
            raise ValueError(
                f"{page}: no '<!-- BEGIN GENERATED {name} ... -->' ... '<!-- END GENERATED {name} -->' marker pair"
            )
        body = make().rstrip("\n") + "\n"
        text = text[: begin.end()] + "\n" + body + "\n" + text[end.start() :]
    return text


def stale(root: Path = ROOT) -> list[str]:
    """The pages whose generated blocks differ from their regeneration."""
    out = []
    for page, blocks in PAGES.items():
        text = (root / page).read_text()
        if render(text, blocks, page=page) != text:
            out.append(page)
    return out


def write(root: Path = ROOT) -> list[str]:
    """Regenerate every page's blocks in place; returns the pages that changed."""
    from common.store.atomic import atomic_write_text

    changed = []
    for page, blocks in PAGES.items():
        path = root / page
        text = path.read_text()
        new = render(text, blocks, page=page)
        if new != text:
            atomic_write_text(path, new)
            changed.append(page)
    return changed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m common.docgen", description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="write nothing; exit 1 if a page is stale")
    args = ap.parse_args(argv)
    if args.check:
        bad = stale()
        for page in bad:
            print(f"{page}: stale; run `adp docs`")
        return 1 if bad else 0
    for page in write():
        print(f"wrote {page}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
