"""The layout rules of the five runtime packages, checked on the source tree: no module
over 800 lines, no import cycle between modules (function-local imports included). The
layer rule itself (who may import whom) is import-linter's (``make test`` runs
``lint-imports`` with the contracts in ``pyproject.toml``)."""

from __future__ import annotations

from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("agent", "ground", "protocol", "sim_bridge", "deploy")
MAX_LINES = 800


@pytest.mark.parametrize("package", PACKAGES)
def test_no_module_over_the_size_limit(package: str) -> None:
    too_long = {str(p.relative_to(ROOT)): n for p in sorted((ROOT / package).rglob("*.py"))
                if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not too_long, f"modules over {MAX_LINES} lines (a seam is missing): {too_long}"


def test_no_import_cycles() -> None:
    graph = grimp.build_graph(*PACKAGES, "bench")
    cycles = sorted({tuple(sorted((m, imp))) for m in graph.modules
                     for imp in graph.find_modules_directly_imported_by(m)
                     if graph.chain_exists(importer=imp, imported=m)})
    assert not cycles, f"modules importing each other (directly or through others): {cycles}"
