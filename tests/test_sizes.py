"""No class over 400 lines and no function over 80 in the packages, unless its docstring says
why it is kept in one piece (a sentence beginning "Kept in one piece")."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("tiltswarm", "onboard", "sitl", "identification", "ground_station")
MAX_CLASS, MAX_FUNCTION = 400, 80
WHY = "Kept in one piece"


def too_long(path: Path) -> list[str]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ClassDef):
            limit = MAX_CLASS
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            limit = MAX_FUNCTION
        else:
            continue
        first = node.decorator_list[0].lineno if node.decorator_list else node.lineno
        n = node.end_lineno - first + 1
        if n > limit and WHY not in (ast.get_docstring(node) or ""):
            out.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}: {n} lines")
    return out


def test_long_classes_and_functions_say_why():
    found = [x for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py")) for x in too_long(p)]
    assert not found, "\n".join(found)


def test_the_rule_catches_a_long_function(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION + 1))
    (tmp_path / "m.py").write_text(f"def f():\n{body}\n")
    global ROOT
    root, ROOT = ROOT, tmp_path
    try:
        assert too_long(tmp_path / "m.py") == [f"m.py:1 f: {MAX_FUNCTION + 2} lines"]
        (tmp_path / "m.py").write_text(f'def f():\n    """{WHY}: a table."""\n{body}\n')
        assert too_long(tmp_path / "m.py") == []
    finally:
        ROOT = root
