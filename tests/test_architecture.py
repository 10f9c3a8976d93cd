"""The house rules of docs/architecture.md, checked on the source tree."""

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src" / "ckil"
# The flow: a room may import the rooms before it in this list (and the side rooms).
FLOW = ["data", "density", "algorithms", "evaluation", "experts", "bench", "quickstart", "cli"]
SIDE = {
    "envs",
    "policies",
    "errors",
    "progress",
    "console",
    "registries",
    "fileio",
    "workers",
    "plotting",
    "__init__",
}


def _imports(path: Path) -> list[tuple[int, str, list[str]]]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.module:
            out.append((node.lineno, node.module, [a.name for a in node.names]))
        elif isinstance(node, ast.Import):
            out += [(node.lineno, a.name, []) for a in node.names]
    return out


def _room(path: Path) -> str:
    return path.relative_to(SRC).parts[0].removesuffix(".py")


def test_no_module_imports_a_private_name_of_another():
    bad = []
    for f in sorted(SRC.rglob("*.py")):
        for line, module, names in _imports(f):
            private = [n for n in names if n.startswith("_") and not n.startswith("__")]
            parts = [p for p in module.split(".") if p.startswith("_") and not p.startswith("__")]
            if module.startswith("ckil") and (private or parts):
                bad.append(f"{f.relative_to(SRC)}:{line}: {module} {private or parts}")
    assert not bad, "private imports:\n" + "\n".join(bad)


def test_imports_follow_the_flow():
    bad = []
    for f in sorted(SRC.rglob("*.py")):
        room = _room(f)
        if room not in FLOW:
            continue
        allowed = set(FLOW[: FLOW.index(room) + 1]) | SIDE
        for line, module, _ in _imports(f):
            if module.startswith("ckil."):
                target = module.split(".")[1]
                if target not in allowed:
                    bad.append(f"{f.relative_to(SRC)}:{line}: {room} imports {module}")
    assert not bad, "imports against the flow:\n" + "\n".join(bad)


def test_side_rooms_import_no_flow_room_but_data():
    # envs and policies sit beside the flow; they may validate data but never train,
    # evaluate or run a sweep.
    bad = []
    for f in sorted(SRC.rglob("*.py")):
        room = _room(f)
        if room not in SIDE - {"__init__"}:
            continue
        for line, module, _ in _imports(f):
            if module.startswith("ckil.") and module.split(".")[1] in set(FLOW) - {"data"}:
                bad.append(f"{f.relative_to(SRC)}:{line}: {room} imports {module}")
    assert not bad, "\n".join(bad)
