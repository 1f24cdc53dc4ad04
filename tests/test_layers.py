"""The package's shape, checked: the import-linter contracts of pyproject.toml hold (layers, no cycles
between siblings), they catch an upward import even inside a function, the module graph is acyclic, and
no hmt_core module imports another inside a function (only slow third-party modules are imported late)."""
import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import grimp
import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT = shutil.which("lint-imports", path=str(Path(sys.executable).parent)) or shutil.which("lint-imports")


def _lint(cwd: Path, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([LINT, "--no-cache"], cwd=cwd, capture_output=True, text=True, env=env)


def test_layer_contracts_hold():
    r = _lint(ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr
    assert "Contracts: 3 kept, 0 broken." in r.stdout


def _planted(tmp_path: Path, rel: str, code: str) -> subprocess.CompletedProcess:
    """lint-imports on a copy of the package with `code` appended to the module file `rel`."""
    shutil.copytree(ROOT / "hmt_core", tmp_path / "hmt_core", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    f = tmp_path / "hmt_core" / rel
    f.write_text(f.read_text() + code)
    return _lint(tmp_path, {**os.environ, "PYTHONPATH": str(tmp_path)})


def test_torch_on_the_car_path_is_caught(tmp_path):
    """The car contract: the bundle runtime reaching torch (even in a function, even indirectly through
    the model builder) breaks it; nothing else does."""
    r = _planted(tmp_path, "sim/track.py", "\n\ndef _late():\n    import torch\n\n    return torch\n")
    assert r.returncode == 1, r.stdout[-3000:] + r.stderr
    assert "hmt_core.sim.track -> torch" in r.stdout
    assert "Contracts: 2 kept, 1 broken." in r.stdout
    assert " ".join(r.stdout.split()).count("model-building code BROKEN") == 1


def test_an_upward_import_inside_a_function_is_caught(tmp_path):
    r = _planted(tmp_path, "models/builder.py", "\n\ndef _upward():\n    from hmt_core.train import laps\n\n    return laps\n")
    assert r.returncode == 1, r.stdout[-3000:] + r.stderr
    assert "hmt_core.models.builder -> hmt_core.train.laps" in r.stdout
    assert "Contracts: 1 kept, 2 broken." in r.stdout  # the layers, and (models <-> train) the package cycle


def _sccs(graph: grimp.ImportGraph) -> list[set[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    mods = sorted(graph.modules)
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in mods:
        if root in index:
            continue
        work = [(root, iter(sorted(graph.find_modules_directly_imported_by(root))))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph.find_modules_directly_imported_by(w)))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = set()
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.add(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(comp)
    return out


def test_the_module_import_graph_is_acyclic():
    graph = grimp.build_graph("hmt_core", cache_dir=None)
    assert len(graph.modules) > 60
    assert "hmt_core.models.builder" in graph.find_modules_directly_imported_by("hmt_core.models.dispatcher")
    assert _sccs(graph) == []


def test_the_cycle_finder_finds_a_cycle():
    graph = grimp.ImportGraph()
    for m in ("a", "a.x", "a.y", "a.z"):
        graph.add_module(m)
    graph.add_import(importer="a.x", imported="a.y")
    graph.add_import(importer="a.y", imported="a.x")
    graph.add_import(importer="a.z", imported="a.x")
    assert _sccs(graph) == [{"a.x", "a.y"}]


LAZY_OK = {"mlflow", "matplotlib", "tqdm"}  # slow to import: imported where they are used


def _function_level_internal_imports() -> list[str]:
    found = []
    for path in sorted((ROOT / "hmt_core").rglob("*.py")):
        tree = ast.parse(path.read_text())
        for fn in ast.walk(tree):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(fn):
                if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "").startswith("hmt_core")):
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
                elif isinstance(node, ast.Import) and any(a.name.startswith("hmt_core") for a in node.names):
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    return found


def test_no_hmt_core_module_is_imported_inside_a_function():
    assert _function_level_internal_imports() == []


@pytest.mark.parametrize("verb", ["sim", "drive", "train", "evaluate", "export"])
def test_package_entry_points_are_shims_onto_their_app(verb):
    text = (ROOT / "hmt_core" / verb / "__main__.py").read_text()
    assert f"from hmt_core.apps.{verb} import main" in text
    assert len([line for line in text.splitlines() if line.strip()]) <= 4
