"""The import rules of the stages hold, as import-linter checks them, and the tests mirror the
folders.

The rules are stated once, as the import-linter contracts of ``[tool.importlinter]`` in
pyproject.toml (``make imports``, part of ``make lint`` and ``make test``): the layers of the
stages above the shared core, no import circle inside a package, model imports no I/O library.
These tests run those contracts, prove that the tool sees the whole package (the package-dir
mapping hides it from tools that find modules by path, so they read a link tree), and check what
the contracts cannot state: that the one exception, a command module importing a stage above
its own, happens inside a function, so that ``preshape --help`` stays cheap and one stage's
import error cannot break another's command.
"""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STAGES = ("model", "replay", "ingest", "datasets", "analysis", "sweeps")
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")
CONTRACTS = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["tool"][
    "importlinter"
]["contracts"]


def _link_tree(root: Path, replace: dict[str, str] | None = None) -> Path:
    """The installed layout as links (the Makefile's ``link_tree``): root/preshape/{core's files,
    model, ...}; ``replace`` maps a file (``model/online.py``) to other text, written into a
    folder of file links instead of the stage's folder link."""
    replace = replace or {}
    package = root / "preshape"
    package.mkdir(parents=True)
    for path in (REPO / "core").glob("*.py"):
        (package / path.name).symlink_to(path)
    for stage in STAGES:
        if any(rel.startswith(f"{stage}/") for rel in replace):
            ignore = shutil.ignore_patterns("__pycache__")
            shutil.copytree(REPO / stage, package / stage, copy_function=os.symlink, ignore=ignore)
        else:
            (package / stage).symlink_to(REPO / stage)
    for rel, text in replace.items():
        (package / rel).unlink()
        (package / rel).write_text(text, encoding="utf-8")
    return root


def _lint_imports(root: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(root)}
    argv = [str(LINT_IMPORTS), "--no-logo", "--no-cache", str(REPO / "pyproject.toml")]
    return subprocess.run(argv, cwd=root, env=env, capture_output=True, text=True, check=False)


def test_the_import_contracts_hold(tmp_path: Path) -> None:
    done = _lint_imports(_link_tree(tmp_path))
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"Contracts: {len(CONTRACTS)} kept, 0 broken." in done.stdout


def test_the_tool_sees_every_module_and_the_imports_between_stages(tmp_path: Path) -> None:
    root = _link_tree(tmp_path)
    probe = (
        "import grimp\n"
        "g = grimp.build_graph('preshape', cache_dir=None)\n"
        "print(len(g.modules))\n"
        "print(g.direct_import_exists("
        "importer='preshape.replay.engine', imported='preshape.model'))"
    )
    env = {**os.environ, "PYTHONPATH": str(root)}
    done = subprocess.run(
        [sys.executable, "-c", probe], cwd=root, env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    files = [*(REPO / "core").glob("*.py")]
    for stage in STAGES:
        files += [p for p in (REPO / stage).rglob("*.py") if "__pycache__" not in p.parts]
    assert done.stdout.split() == [str(len(files)), "True"]


def test_a_bad_import_and_a_circle_break_their_contracts(tmp_path: Path) -> None:
    rotations = (REPO / "model" / "rotations.py").read_text(encoding="utf-8")
    online = (REPO / "model" / "online.py").read_text(encoding="utf-8")
    root = _link_tree(
        tmp_path,
        {
            # model (pure math) reaching up to the sweeps
            "model/rotations.py": rotations + "\nimport preshape.sweeps.spec\n",
            # the circle hmm -> online -> hmm
            "model/online.py": online + "\nfrom preshape.model.hmm import GaussianHMM\n",
        },
    )
    done = _lint_imports(root)
    assert done.returncode == 1, done.stdout + done.stderr
    assert f"Contracts: {len(CONTRACTS) - 2} kept, 2 broken." in done.stdout
    assert "preshape.model.rotations -> preshape.sweeps.spec" in done.stdout
    assert "No cycles are allowed in preshape.model." in done.stdout


def _top_level_imports(path: Path) -> set[str]:
    """The modules ``path`` imports when it is imported (not under ``if TYPE_CHECKING:``, not
    inside a function)."""
    found: set[str] = set()
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found |= {node.module} | {f"{node.module}.{a.name}" for a in node.names}
        elif isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
    return found


def test_the_exceptions_are_command_modules_importing_inside_a_function() -> None:
    (stages,) = [c for c in CONTRACTS if c["id"] == "stages"]
    assert stages["ignored_imports"]
    for rule in stages["ignored_imports"]:
        importer, imported = (part.strip() for part in rule.split("->"))
        parts = importer.split(".")
        assert parts[-1].startswith("cli"), f"{rule}: only a command module may be an exception"
        path = REPO.joinpath(*parts[1:]).with_suffix(".py")
        assert path.is_file(), rule
        assert imported not in _top_level_imports(path), f"{rule}: imported at module level"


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
