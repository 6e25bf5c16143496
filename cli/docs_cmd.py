"""``adp docs``: regenerate the docs' generated blocks (the wire schemas in docs/transport.md, the methods table in
docs/architecture.md) from the code that defines them (``common/docgen.py``)."""

from __future__ import annotations

from typing import Annotated

import typer


def register(app: typer.Typer) -> None:
    @app.command("docs")
    def docs(
        check: Annotated[bool, typer.Option("--check", help="write nothing; exit 1 if a page is stale")] = False,
    ) -> None:
        """Write the generated tables into the docs pages (deterministic: run it after changing a schema or a
        method; tests/test_docs.py fails while a page is stale)."""
        from common import docgen

        if check:
            bad = docgen.stale()
            for page in bad:
                typer.secho(f"{page}: stale; run `adp docs`", fg=typer.colors.RED, err=True)
            raise typer.Exit(1 if bad else 0)
        changed = docgen.write()
        typer.echo("\n".join(f"wrote {p}" for p in changed) if changed else "docs are up to date")
