"""The generated blocks of the docs (common/docgen.py) are what the code generates: the wire schemas in
docs/transport.md, the methods table in docs/architecture.md. Run ``adp docs`` after changing either."""

from __future__ import annotations

from pathlib import Path

import pytest

from common import docgen
from common.wire.codec import schema_table
from common.wire.messages import REGISTRY


@pytest.mark.parametrize("page", sorted(docgen.PAGES))
def test_generated_blocks_are_up_to_date(page: str) -> None:
    text = (docgen.ROOT / page).read_text()
    assert docgen.render(text, docgen.PAGES[page], page=page) == text, f"{page} is stale: run `adp docs`"


def test_every_schema_and_field_is_on_the_transport_page() -> None:
    text = (docgen.ROOT / "docs/transport.md").read_text()
    for s in REGISTRY.values():
        assert f"### `{s.name}` v{s.version} — " in text
        for name in s.fields:
            assert f"| `{name}` |" in text, f"{s.name}.{name}"


def test_a_drifted_page_is_found_and_rewritten(tmp_path: Path) -> None:
    """Hand-edit a generated row: ``stale`` names the page, ``write`` restores it and leaves the prose alone."""
    for page in docgen.PAGES:
        (tmp_path / page).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / page).write_text((docgen.ROOT / page).read_text())
    path = tmp_path / "docs/transport.md"
    good = path.read_text()
    path.write_text(good.replace("| `policy_incarnation` |", "| `policy_incarnation_old` |") + "\nprose after\n")
    assert docgen.stale(tmp_path) == ["docs/transport.md"]
    assert docgen.write(tmp_path) == ["docs/transport.md"] and docgen.stale(tmp_path) == []
    assert path.read_text() == good + "\nprose after\n"
    assert schema_table(REGISTRY.values()) in good


def test_missing_markers_are_an_error() -> None:
    with pytest.raises(ValueError, match="BEGIN GENERATED schemas"):
        docgen.render("no markers here\n", docgen.PAGES["docs/transport.md"])
