"""The shape of the code that docs/architecture.md promises, counted by scripts/import_graph.py."""

import re
import subprocess
import sys

from conftest import ROOT


def test_the_rooms_stay_apart_and_only_storage_asks_whether_a_location_is_a_url():
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "import_graph.py"), "--list"], cwd=ROOT,
                          capture_output=True, text=True, check=True)
    counts = {m.group(2): int(m.group(1)) for m in re.finditer(r"^\s*(\d+)\s+(\S.*)$", proc.stdout, re.M)}
    must_be_none = ["cycles", "cycles through imports hidden inside functions",
                    "modules outside storage that ask whether a location is a URL", "stage-to-stage imports",
                    "imports against the rooms' order", "modules outside runtime.signals that set how a signal is handled",
                    "modules outside the output shell that take a lock or open an output"]
    light = next(k for k in counts if k.startswith("of them, of modules that load no heavy dependency"))
    for title in must_be_none + [light]:
        assert counts[title] == 0, f"{title}: {counts[title]}\n{proc.stdout}"


def test_every_old_import_path_gives_the_module_at_its_new_place_for_one_release():
    import importlib
    import warnings

    from occgen._moved import MOVED

    for old, new in [*MOVED.items(), ("occgen.faces.folder", "occgen.inputs.faces.folder"),
                     ("occgen.recognizers.dlib", "occgen.models.recognizers.dlib")]:
        first = old not in sys.modules  # an old name warns the first time it is imported
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            module = importlib.import_module(old)
        assert module is importlib.import_module(new), old  # one module, never a second copy
        assert module.__spec__.name == new, old  # its own spec, not the old name's
        if first:
            assert any(issubclass(w.category, DeprecationWarning) and new in str(w.message) for w in caught), old
