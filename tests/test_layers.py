"""The packages' layering, read from every module's imports (function-level ones included).

From the bottom up: ``tiltswarm`` (the shared base), ``onboard`` (the flight software),
``identification`` and ``sitl`` (beside each other), ``ground_station`` (on top: it launches
vehicles and designs from identified models). A package imports only packages below it; the
command line (:mod:`ground_station.cli`, run through ``python -m tiltswarm`` as well) sits on
top of all of them and nothing imports it. The ground station takes from identification what
identification is for - the NI classification, fitting a log, the excitation plan - and no LTI
helper: those have one home below both (:mod:`tiltswarm.lti`).
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: What each package must not import.
FORBIDDEN = {
    "tiltswarm": {"sitl", "onboard", "ground_station", "identification"},
    "onboard": {"sitl", "ground_station", "identification"},
    "identification": {"ground_station", "sitl"},
    "sitl": {"ground_station", "identification"},
}
#: Entry points: modules run, never imported, so above every package.
ENTRY_POINTS = {"tiltswarm/__main__.py", "ground_station/cli.py"}
#: What the ground station may import from identification (None: any public name).
FOR_GROUND_STATION = {
    "identification.ni_properties": {"classify", "ni_lemma"},
    "identification.from_log": None,
    "identification.excite": None,
}
#: Breaches being mended ("module: what it imports"); the test holds them to exactly this list.
KNOWN: set[str] = set()


def modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def imports(path: Path) -> list[tuple[str, list[str]]]:
    """Every absolute import in ``path``: (module, names taken from it; [] for ``import m``)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(a.name, []) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.module, [a.name for a in node.names]))
    return found


def breaches() -> set[str]:
    out = set()
    for package, forbidden in FORBIDDEN.items():
        for path in modules(package):
            rel = str(path.relative_to(ROOT))
            if rel not in ENTRY_POINTS:
                out |= {f"{rel}: {m}" for m, _ in imports(path) if m.split(".")[0] in forbidden}
    for path in modules("ground_station"):
        rel = str(path.relative_to(ROOT))
        if rel in ENTRY_POINTS:
            continue
        for m, names in imports(path):
            if m.split(".")[0] != "identification":
                continue
            allowed = FOR_GROUND_STATION.get(m, set())
            out |= {
                f"{rel}: {m}.{n}"
                for n in names or ["*"]
                if n.startswith("_") or (allowed is not None and n not in allowed)
            }
    return out


def test_packages_import_only_below_them():
    found = breaches()
    assert not found - KNOWN, "\n".join(sorted(found - KNOWN))
    assert not KNOWN - found, f"mended, take off KNOWN: {sorted(KNOWN - found)}"


@pytest.mark.parametrize("package", [*FORBIDDEN, "ground_station"])
def test_nothing_imports_the_command_line(package):
    wrong = [
        f"{path.relative_to(ROOT)}: {m}"
        for path in modules(package)
        if str(path.relative_to(ROOT)) not in ENTRY_POINTS
        for m, _ in imports(path)
        if m == "ground_station.cli"
    ]
    assert not wrong, wrong
