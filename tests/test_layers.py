"""The packages' layering, read from every module's imports (function-level ones included).

From the bottom up: ``tiltswarm`` (the shared base), ``onboard`` (the flight software),
``identification`` and ``sitl`` (beside each other), ``ground_station`` (on top: it launches
vehicles and designs from identified models). A package imports only packages below it; the
command line (:mod:`ground_station.cli`, run through ``python -m tiltswarm`` as well) sits on
top of all of them and nothing imports it. The ground station takes from identification what
identification is for - the NI classification, fitting a log, the excitation plan - and no LTI
helper: those have one home below both (:mod:`tiltswarm.lti`).

Inside the ground station, by role, from the bottom up (:data:`GS_LAYERS`): the mathematics
(``analysis/``), the mission model (``mission``, ``mission_keys``, ``generate``, ``summary``),
the design (``design/``), what people look at (``view/``), the station that flies
(``runtime/``: it shows itself live, so it stands on the view), and the command line. A module
imports only its own layer and those below; and no group of modules imports itself round in a
circle.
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


#: The ground station's layers, bottom first: a module's layer is its sub-package, or for a
#: module at the package's root, the name given here.
GS_LAYERS = ("analysis", "model", "design", "view", "runtime", "cli")
GS_ROOT_LAYER = {
    "mission": "model",
    "mission_keys": "model",
    "generate": "model",
    "summary": "model",
    "cli": "cli",
}


def gs_module(path: Path) -> str:
    return ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")


def gs_layer(module: str) -> str | None:
    """The layer of ``ground_station.X...`` (None: the package itself)."""
    parts = module.split(".")
    if len(parts) < 2:
        return None
    return parts[1] if parts[1] in GS_LAYERS else GS_ROOT_LAYER[parts[1]]


def gs_edges(root: Path = ROOT) -> dict[str, set[str]]:
    """Module -> the ground-station modules it imports (packages resolved to their modules)."""
    known = {gs_module(p) for p in modules("ground_station")}
    out: dict[str, set[str]] = {}
    for path in modules("ground_station"):
        here = gs_module(path)
        deps = set()
        for m, names in imports(path):
            if not m.startswith("ground_station"):
                continue
            # ``from ground_station.view import live``: the module is the package plus the name
            deps |= {f"{m}.{n}" for n in names if f"{m}.{n}" in known} or {m}
        out[here] = {d for d in deps if d != here and d != "ground_station"}
    return out


def upward(edges: dict[str, set[str]]) -> list[str]:
    rank = {name: k for k, name in enumerate(GS_LAYERS)}
    wrong = []
    for mod, deps in sorted(edges.items()):
        lm = gs_layer(mod)
        for d in sorted(deps):
            ld = gs_layer(d)
            if lm is not None and ld is not None and rank[ld] > rank[lm]:
                wrong.append(f"{mod} ({lm}) imports {d} ({ld})")
    return wrong


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected groups of more than one module (Tarjan)."""
    index, low, stack, on, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                found.append(sorted(group))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def test_every_ground_station_module_has_a_layer():
    for path in modules("ground_station"):
        mod = gs_module(path)
        assert mod == "ground_station" or gs_layer(mod) in GS_LAYERS, mod


def test_ground_station_roles_import_only_below_them():
    wrong = upward(gs_edges())
    assert not wrong, "\n".join(wrong)


def test_no_import_cycle_in_the_ground_station():
    assert cycles(gs_edges()) == []


def test_a_planted_upward_import_is_caught():
    """The rule reads function-level imports too: a design module reaching into the runtime,
    inside a function, is a breach, and a view module imported back from the analysis closes a
    circle."""
    edges = gs_edges()
    planted = {k: set(v) for k, v in edges.items()}
    planted["ground_station.design.gate"].add("ground_station.runtime.shard")
    assert upward(planted) == [
        "ground_station.design.gate (design) imports ground_station.runtime.shard (runtime)"
    ]
    ring = {"a.x": {"a.y"}, "a.y": {"a.z"}, "a.z": {"a.x"}, "a.w": {"a.x"}}
    assert cycles(ring) == [["a.x", "a.y", "a.z"]]
