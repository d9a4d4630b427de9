"""The import graph of the stages is the DAG of DESIGN §2, and the tests mirror the folders.

A stage imports only the stages before it (``model`` ← ``replay`` ← ``datasets``; ``ingest`` reads
``model`` only; ``analysis`` reads ``model`` and, for the report's single-trial figures, the
replay's figure and the study files of ``datasets``; ``sweeps`` sits above them all), and everyone
may import the shared core. No stage imports one that imports it. The command-line modules
(``cli*.py``) are the composition root: they may import any stage, but only inside a function,
so that ``preshape --help`` stays cheap and one stage's import error cannot break another's
command.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
STAGES = ("model", "replay", "ingest", "datasets", "analysis", "sweeps")
ALLOWED: dict[str, set[str]] = {
    "core": set(),
    "model": {"core"},
    "replay": {"core", "model"},
    "datasets": {"core", "model", "replay"},
    "ingest": {"core", "model"},
    "analysis": {"core", "model", "replay", "datasets"},
    "sweeps": {"core", *STAGES},
}


def _stage(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] != "preshape":
        return None
    return parts[1] if len(parts) > 1 and parts[1] in STAGES else "core"


def _imports(path: Path) -> list[tuple[str, bool]]:
    """(imported module, at run time at module level) for every absolute import in ``path``.

    Imports under ``if TYPE_CHECKING:`` never run, so they count as lazy.
    """
    tree = ast.parse(path.read_text(encoding="utf-8"))
    top = {id(node) for node in tree.body}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        found += [(name, id(node) in top) for name in names]
    return found


@pytest.mark.parametrize("folder", ["core", *STAGES])
def test_each_stage_imports_only_the_stages_before_it(folder: str) -> None:
    wrong = []
    for path in sorted((REPO / folder).rglob("*.py")):
        composition_root = path.name.startswith("cli")
        for module, at_top in _imports(path):
            stage = _stage(module)
            if stage is None or stage == folder or stage in ALLOWED[folder]:
                continue
            if composition_root and not at_top:
                continue
            wrong.append(f"{path.relative_to(REPO)} imports {module}")
    assert not wrong, "\n".join(wrong)


def test_no_checkout_folder_shadows_the_installed_namespace() -> None:
    # the core is core/, installed as `preshape`: a folder named preshape/ at the top of the
    # checkout would be imported instead of the installed package whenever the checkout is on
    # sys.path (as it is under pytest)
    assert not (REPO / "preshape").exists()
    for stage in STAGES:
        assert (REPO / stage / "__init__.py").is_file(), stage


def test_the_tests_mirror_the_package_folders() -> None:
    flat = sorted(p.name for p in (REPO / "tests").glob("test_*.py"))
    # only what belongs to no single stage sits at the top: the Makefile pipeline and the layout
    assert all(name.startswith(("test_pipeline", "test_layout")) for name in flat), flat
    for folder in ["core", *STAGES]:
        assert (REPO / "tests" / folder / "__init__.py").is_file(), folder
