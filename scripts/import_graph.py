"""Count what the code's shape promises, from the import graph of the ``occgen`` package (the CLI
in ``cli/`` included, as ``occgen.cli``):

* cycles: groups of modules that import each other, at module level, and counting the imports
  hidden inside functions too;
* hidden imports: an import of an occgen module inside a function (an import inside a function
  is for an optional heavy dependency only), and of them those of a module that loads none of
  the heavy dependencies (``HEAVY``) at import, itself or through what it imports: those should
  be none;
* URL askers: modules outside ``occgen.storage`` that ask whether a location is a URL (``is_url``,
  or a folder's ``remote`` flag);
* stage-to-stage imports: among the stages (``occgen.stages``);
* imports against the rooms' order: a module of one room (``occgen.core``, ``occgen.storage``, ...)
  that imports a room above it in :data:`ROOMS`, or a sibling, other than the crossings
  :data:`CROSSINGS` names with their reasons;
* signal handlers: modules outside ``occgen.runtime.signals`` that set how a signal is handled
  (``signal.signal``, ``pthread_sigmask``, ``set_wakeup_fd``);
* lock takers: modules outside the output shell (``occgen.runtime.output``, ``occgen.runtime.stage``,
  ``occgen.storage``) that take a lock or open an output themselves.

    python scripts/import_graph.py [--list]

``--list`` names each one found.  Each count should be 0.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STAGES = {f"occgen.stages.{name}" for name in ("extract", "compose", "render", "embed", "export", "preview")}
#: the rooms, from the bottom up: a room imports only the rooms of the groups before its own (the
#: package root, ``occgen``, is everyone's); rooms in one group are siblings and import none of
#: each other.  docs/architecture.md draws the same order.
ROOMS = [{"schemas"}, {"core"}, {"storage"}, {"sim"}, {"formats"}, {"inputs"}, {"runtime"}, {"models"},
         {"stages"}, {"train", "evaluation"}, {"robot"}, {"api"}, {"demo"}, {"cli"}]
#: imports that go against the order on purpose: (module, the room it imports) and why
CROSSINGS = {("occgen.core.config", "storage"): "a path field refuses a URL, and only storage says what a URL is"}
SHELL = ("occgen.runtime.output", "occgen.runtime.stage", "occgen.storage")
LOCKS = {"lock_for", "FolderLock", "ObjectLock", "open_output"}
SIGNAL_SETTERS = {"signal", "pthread_sigmask", "set_wakeup_fd"}
#: the dependencies whose import costs the CLI's start (torch alone takes about a second) or that are
#: optional extras: an occgen module that loads one at import may be imported inside a function
HEAVY = {"torch", "onnxruntime", "dlib", "ray", "lance", "webdataset", "datasets", "pandas", "matplotlib"}


def modules() -> dict[str, Path]:
    out = {}
    for base, package in ((ROOT / "occgen", "occgen"),):
        for path in sorted(base.rglob("*.py")):
            parts = list(path.relative_to(base).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join([package, *parts])] = path
    return out


def _resolve(name: str, node: ast.ImportFrom | ast.Import, package: str, known) -> list[str]:
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name in known]
    base = node.module or ""
    if node.level:
        parts = package.split(".")[: len(package.split(".")) - node.level + 1]
        base = ".".join(parts + ([node.module] if node.module else []))
    found = []
    for alias in node.names:
        full = f"{base}.{alias.name}"
        found.append(full if full in known else base)
    return [f for f in found if f in known]


def graph():
    known = modules()
    top, hidden, askers, lockers, outside = {}, [], [], [], {}
    handlers = []
    for name, path in known.items():
        tree = ast.parse(path.read_text(), str(path))
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        top[name], outside[name] = set(), set()
        functions = [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]
        inner = {id(n) for f in functions for n in ast.walk(f) if isinstance(n, (ast.Import, ast.ImportFrom))}
        typing_only = {id(n) for block in ast.walk(tree) if isinstance(block, ast.If) and _type_checking(block.test)
                       for n in ast.walk(block) if isinstance(n, (ast.Import, ast.ImportFrom))}
        called_funcs = {id(n.func) for n in ast.walk(tree) if isinstance(n, ast.Call)}
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)) and id(node) not in typing_only:
                targets = [t for t in _resolve(name, node, package, known) if t != name]
                if id(node) in inner:
                    hidden += [(name, t) for t in targets]
                else:
                    top[name].update(targets)
                    outside[name].update(_third_party(node))
            if not name.startswith("occgen.storage"):
                called = node.attr if isinstance(node, ast.Attribute) else node.id if isinstance(node, ast.Name) else None
                # is_url, or a folder's ``remote`` read (not Ray's ``.remote(...)`` call)
                if called == "is_url" or (called == "remote" and isinstance(node, ast.Attribute)
                                          and id(node) not in called_funcs):
                    askers.append(name)
                if called in LOCKS and not name.startswith(SHELL):
                    lockers.append(name)
            if isinstance(node, ast.Attribute) and node.attr in SIGNAL_SETTERS and isinstance(node.value, ast.Name) \
                    and node.value.id == "signal" and name != "occgen.runtime.signals":
                handlers.append(name)
    return top, hidden, sorted(set(askers)), sorted(set(lockers)), outside, sorted(set(handlers))


def _type_checking(test: ast.expr) -> bool:
    """Whether an ``if`` tests ``TYPE_CHECKING``: its imports are for type checkers and never run."""
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or \
        (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _third_party(node: ast.Import | ast.ImportFrom) -> set[str]:
    """The top-level names of the packages outside occgen that an import statement names."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        names = [] if node.level or not node.module else [node.module]
    return {n.split(".")[0] for n in names} - {"occgen"}


def heavy_modules(top: dict[str, set[str]], outside: dict[str, set[str]]) -> set[str]:
    """The occgen modules whose import loads a heavy dependency (HEAVY), themselves or through the
    occgen modules they import at module level."""
    heavy = {m for m, names in outside.items() if names & HEAVY}
    grown = True
    while grown:
        more = {m for m, ts in top.items() if m not in heavy and ts & heavy}
        heavy |= more
        grown = bool(more)
    return heavy


def cycles(top: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected groups of more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in top.get(v, ()):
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
                out.append(sorted(group))

    sys.setrecursionlimit(10000)
    for v in top:
        if v not in index:
            visit(v)
    return out


def room_of(module: str) -> str | None:
    """The room of an occgen module (``occgen.stages.compose`` -> ``stages``); None for the package
    root and its own modules (``occgen._moved``)."""
    parts = module.split(".")
    if len(parts) < 2 or not any(parts[1] in group for group in ROOMS):
        return None
    return parts[1]


def against_the_order(top: dict[str, set[str]], hidden: list[tuple[str, str]]) -> list[tuple[str, str]]:
    """Every import, at module level or inside a function, of a room by a room that may not import it."""
    level = {room: k for k, group in enumerate(ROOMS) for room in group}
    edges = {(a, b) for a, ts in top.items() for b in ts} | set(hidden)
    found = []
    for a, b in sorted(edges):
        ra, rb = room_of(a), room_of(b)
        if ra is None or rb is None or ra == rb or (a, rb) in CROSSINGS:
            continue
        if level[rb] >= level[ra]:
            found.append((a, b))
    return found


def _parents(name: str) -> set[str]:
    parts = name.split(".")
    return {".".join(parts[:k]) for k in range(1, len(parts))}


def main() -> None:
    top, hidden, askers, lockers, outside, handlers = graph()
    heavy = heavy_modules(top, outside)
    light = sorted({(a, b) for a, b in hidden if b not in heavy})
    # a package's __init__ that re-exports its own modules is not a cycle with them
    found = [g for g in cycles({m: {t for t in ts if t not in _parents(m)} for m, ts in top.items()})]
    stage_imports = sorted((a, b) for a, ts in top.items() for b in ts if a in STAGES and b in STAGES)
    stage_imports += sorted((a, b) for a, b in hidden if a in STAGES and b in STAGES)
    everything = {m: set(ts) for m, ts in top.items()}
    for a, b in hidden:
        everything[a].add(b)
    dodged = cycles({m: {t for t in ts if t not in _parents(m)} for m, ts in everything.items()})
    rows = [("cycles", found), ("cycles through imports hidden inside functions", dodged),
            ("hidden imports of occgen modules", sorted(set(hidden))),
            ("  of them, of modules that load no heavy dependency (" + ", ".join(sorted(HEAVY)) + ")", light),
            ("modules outside storage that ask whether a location is a URL", askers),
            ("stage-to-stage imports", stage_imports),
            ("imports against the rooms' order", against_the_order(top, hidden)),
            ("modules outside the output shell that take a lock or open an output", lockers),
            ("modules outside runtime.signals that set how a signal is handled", handlers)]
    for title, items in rows:
        print(f"{len(items):4d}  {title}")
        if "--list" in sys.argv:
            for item in items:
                print("        " + (" -> ".join(item) if isinstance(item, (tuple, list)) else item))


if __name__ == "__main__":
    main()
