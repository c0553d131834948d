"""Issue 16 item 6: every imported package declared; the robot install has no plotting or simulation extras;
LICENSE matches pyproject; constraints/robot.txt pins every robot dependency within pyproject's ranges."""

from __future__ import annotations

import ast
import re
import sys
import tomllib
from importlib.metadata import packages_distributions
from pathlib import Path

from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[2]
SRC = ROOT / "src" / "iiwa_comanip"
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
#: modules that may use the `sim` extra (plots, progress bars); they check for it (errors.require_extra)
#: modules installed by cmeel wheels (under cmeel.prefix), which importlib.metadata does not map
CMEEL = {"pinocchio": "pin", "eigenpy": "eigenpy"}
SIM_ONLY = {"sim/figures.py", "sim/experiment.py", "commands/simulate.py", "commands/experiment.py"}


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _reqs(items: list[str]) -> dict[str, Requirement]:
    return {_norm(r.name): r for r in map(Requirement, items)}


BASE = _reqs(PYPROJECT["project"]["dependencies"])
EXTRAS = {k: _reqs(v) for k, v in PYPROJECT["project"]["optional-dependencies"].items()}


def _imports() -> dict[str, set[str]]:
    """Top-level third-party module -> files of src/ importing it."""
    out: dict[str, set[str]] = {}
    for p in SRC.rglob("*.py"):
        for n in ast.walk(ast.parse(p.read_text())):
            names = [a.name for a in n.names] if isinstance(n, ast.Import) else (
                [n.module] if isinstance(n, ast.ImportFrom) and n.level == 0 and n.module else [])
            for name in names:
                top = name.split(".")[0]
                if top not in sys.stdlib_module_names and top != "iiwa_comanip":
                    out.setdefault(top, set()).add(str(p.relative_to(SRC)))
    return out


def test_every_imported_package_is_declared() -> None:
    dists = packages_distributions()
    declared = set(BASE) | {n for e in EXTRAS.values() for n in e}
    for module, files in _imports().items():
        owners = {_norm(d) for d in dists.get(module, [])} or {CMEEL.get(module, _norm(module))}
        assert owners & declared, f"{module} (imported by {sorted(files)}) comes from {owners or '?'}: not declared"


def test_robot_install_has_no_plotting_or_simulation_extras() -> None:
    assert not {"matplotlib", "tqdm", "example-robot-data"} & set(BASE)
    assert {"matplotlib", "tqdm"} <= set(EXTRAS["sim"])
    assert set(EXTRAS["gpio"]) == {"gpiod"}
    dists = packages_distributions()
    for module, files in _imports().items():
        owners = {_norm(d) for d in dists.get(module, [])}
        if owners & set(EXTRAS["sim"]):
            assert files <= SIM_ONLY, f"{module} imported outside the sim commands: {sorted(files - SIM_ONLY)}"
    setup = (ROOT / "tools" / "setup").read_text()
    assert "'.[sim,dev]'" in setup


def test_license_file_matches_pyproject() -> None:
    assert PYPROJECT["project"]["license"] == "Apache-2.0"
    text = (ROOT / "LICENSE").read_text()
    assert "Apache License" in text and "Version 2.0, January 2004" in text
    assert "END OF TERMS AND CONDITIONS" in text


def test_constraints_pin_every_robot_dependency_within_its_range() -> None:
    lines = [ln for ln in (ROOT / "constraints" / "robot.txt").read_text().splitlines()
             if ln.strip() and not ln.startswith("#")]
    pins = {}
    for ln in lines:
        name, sep, version = ln.partition("==")
        assert sep and version, ln
        pins[_norm(name)] = version
    assert "iiwa-comanip" not in pins
    for name, req in {**BASE, **EXTRAS["gpio"]}.items():
        assert name in pins, f"{name} not pinned in constraints/robot.txt (tools/pin-robot)"
        assert req.specifier.contains(pins[name], prereleases=True), f"{name}=={pins[name]} outside {req.specifier}"
    assert not {"matplotlib", "tqdm"} & set(pins)


def test_constraints_pin_the_whole_robot_install() -> None:
    """Not only the direct dependencies: everything they require in turn (their metadata, as installed
    here, markers evaluated for this machine), so ``pip install -c constraints/robot.txt '.[gpio]'`` installs
    the versions tested and nothing unpinned; the file says how it is regenerated, and README says so too."""
    from importlib.metadata import PackageNotFoundError, requires

    text = (ROOT / "constraints" / "robot.txt").read_text()
    pins = {_norm(ln.partition("==")[0]) for ln in text.splitlines() if ln.strip() and not ln.startswith("#")}
    assert "tools/pin-robot" in text and "tools/pin-robot" in (ROOT / "README.md").read_text()
    todo = list({**BASE, **EXTRAS["gpio"]}.values())
    seen: set[str] = set()
    while todo:
        req = todo.pop()
        name = _norm(req.name)
        if name in seen or (req.marker is not None and not req.marker.evaluate({"extra": ""})):
            continue
        seen.add(name)
        assert name in pins, f"{name} (needed by the robot install) not pinned in constraints/robot.txt"
        try:
            todo += [Requirement(r) for r in requires(req.name) or []]
        except PackageNotFoundError:          # not installed here (gpiod in a dev install): its pin suffices
            continue
    assert len(seen) >= len(BASE)
