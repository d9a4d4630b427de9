"""The wheel installs one top-level name, ``preshape``, and works beside unrelated packages.

The stage folders sit at the top of the checkout but install as ``preshape.<stage>``; a generic
name such as ``datasets`` (Hugging Face's package) or ``model`` installed beside it must neither be
overwritten by the wheel nor shadow preshape's own stages.
"""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
STAGES = ("model", "replay", "ingest", "datasets", "analysis", "sweeps")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The wheel, built by the backend the test extra installs (no isolated build environment:
    ``make setup`` builds the project through one, from ``[build-system]``)."""
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--quiet",
         "-w", str(out), str(REPO)],
        check=True,
        capture_output=True,
    )  # fmt: skip
    (built,) = out.glob("preshape-*.whl")
    return built


def test_the_wheel_installs_preshape_as_its_only_top_level_package(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        tops = {n.split("/", 1)[0] for n in names}
        dist_info = next(t for t in tops if t.endswith(".dist-info"))
        top_level = z.read(f"{dist_info}/top_level.txt").decode().split()
    assert tops == {"preshape", dist_info}
    assert top_level == ["preshape"]
    for stage in STAGES:
        assert f"preshape/{stage}/__init__.py" in names, stage
    # the data the stages read at run time travel with them
    assert "preshape/datasets/studies/paper.toml" in names
    assert "preshape/datasets/msgs/preshape_msgs/msg/Intention.msg" in names
    assert "preshape/ingest/topicmaps/default.toml" in names
    assert "preshape/sweeps/specs/smoke.toml" in names
    assert "preshape/datasets/recording/foxglove_layout.json" in names


def _standins(root: Path) -> Path:
    """Unrelated top-level packages named like preshape's stage folders."""
    for name in ("datasets", "model", "replay", "analysis"):
        pkg = root / name
        pkg.mkdir(parents=True)
        (pkg / "__init__.py").write_text(f"WHO = 'an unrelated {name} package'\n")
    return root


def test_the_command_works_beside_an_unrelated_datasets_package(
    wheel: Path, tmp_path: Path
) -> None:
    site = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "--quiet", "--target", str(site),
         str(wheel)],
        check=True,
        capture_output=True,
    )  # fmt: skip
    others = _standins(tmp_path / "others")
    # the unrelated packages come first on the path, as a site-packages install would put them
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(others), str(site)])}
    work = tmp_path / "work"
    work.mkdir()
    (work / "model.py").write_text("raise RuntimeError('a user script named model.py')\n")

    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            [sys.executable, *args], cwd=work, env=env, capture_output=True, text=True, check=False
        )

    probe = run(
        "-c",
        "import datasets, preshape, preshape.datasets, preshape.replay.cli;"
        "from preshape.datasets import load_scene;"
        "print(datasets.WHO); print(preshape.__file__);"
        "print(len(load_scene('tripod').configurations.names))",
    )
    assert probe.returncode == 0, probe.stderr
    who, where, n_configurations = probe.stdout.split("\n")[:3]
    assert who == "an unrelated datasets package"
    assert Path(where).is_relative_to(site)
    assert n_configurations == "2"

    # --help imports every subcommand's module (preshape.datasets.cli among them)
    helped = run("-m", "preshape", "--help")
    assert helped.returncode == 0, helped.stderr
    for command in ("synth", "ingest", "train", "replay", "analyze", "report", "sweep"):
        assert command in helped.stdout
