"""The package's layers import one way: kernels <- core <- scenes <- training (examples above all).

The graph is read from the sources (every import statement, lazy ones inside functions too), so a
cycle hidden behind a function-level import fails as well.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# the installed package's module name -> source folder (pyproject.toml maps kernels/ and scenes/)
FOLDERS = {"splatkit": ROOT / "splatkit", "splatkit.kernels": ROOT / "kernels", "splatkit.scenes": ROOT / "scenes"}
TRAINING = ("splatkit.models", "splatkit.pretrain", "splatkit.downstream")
LAYERS = ("kernels", "core", "scenes", "training")


def layer(module: str) -> str:
    if module.startswith("splatkit.kernels"):
        return "kernels"
    if module.startswith("splatkit.scenes"):
        return "scenes"
    if module.startswith(TRAINING):
        return "training"
    return "core"


def modules() -> dict[str, Path]:
    out = {}
    for pkg, folder in FOLDERS.items():
        for path in folder.rglob("*.py"):
            rel = path.relative_to(folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            name = ".".join([pkg, *parts])
            if pkg == "splatkit" and parts and parts[0] in ("kernels", "scenes"):
                continue
            out[name] = path
    return out


def imports(name: str, path: Path, known: set[str]) -> set[str]:
    """splatkit modules that ``name`` imports anywhere in its source."""
    tree = ast.parse(path.read_text())
    is_pkg = path.name == "__init__.py"
    out = set()
    for node in ast.walk(tree):
        targets = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = name.split(".") if is_pkg else name.split(".")[:-1]
                pkg = pkg[: len(pkg) - (node.level - 1)]
                base = ".".join(pkg + ([base] if base else []))
            targets = [base] + [f"{base}.{a.name}" for a in node.names]
        for t in targets:
            while t and t not in known:  # the deepest known module of a dotted name
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    return out


def graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    return {m: imports(m, p, known) for m, p in mods.items()}


def test_layers_import_only_downwards():
    bad = []
    for m, deps in graph().items():
        for d in deps:
            if d == "splatkit":  # the package itself: its __init__ is core
                d_layer = "core"
            else:
                d_layer = layer(d)
            if LAYERS.index(d_layer) > LAYERS.index(layer(m)):
                bad.append(f"{m} ({layer(m)}) imports {d} ({d_layer})")
    assert not bad, "\n".join(sorted(bad))


def test_kernels_import_only_warp():
    for m, deps in graph().items():
        if layer(m) == "kernels":
            assert all(d.startswith("splatkit.kernels") for d in deps), (m, deps)


def test_no_import_cycle():
    g = graph()
    # the package __init__ re-exports its modules; edges into it from its own modules are not cycles
    g = {m: {d for d in deps if d != "splatkit"} for m, deps in g.items()}
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[str] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(g.get(m, ())):
            if state.get(d) == 1:
                cycles.append(" -> ".join(stack[stack.index(d):] + [d]))
            elif d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(g):
        if m not in state:
            visit(m)
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_import_has_no_side_effects():
    # Warp is not initialised, Warp's settings are untouched and nothing is printed by the import;
    # the core does not pull in the simulator, USD, TensorBoard or OpenCV
    code = """
import sys, warp as wp
level = wp.config.log_level
import splatkit
from warp._src import context
assert context.runtime is None, "Warp initialised at import"
assert wp.config.log_level == level
heavy = [m for m in ("newton", "pxr", "tensorboard", "cv2", "trimesh", "scipy") if m in sys.modules]
assert not heavy, heavy
print("ok")
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout == "ok\n" and r.stderr == "", (r.stdout, r.stderr)


def test_first_render_prints_nothing():
    code = """
import torch, splatkit
g = torch.Generator().manual_seed(0)
n = 50
means = torch.randn(n, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 3.0])
K = torch.tensor([[[30.0, 0, 16], [0, 30.0, 16], [0, 0, 1]]])
img, _, _ = splatkit.rasterization(means, torch.randn(n, 4, generator=g), torch.rand(n, 3, generator=g) * 0.1,
                                   torch.rand(n, generator=g), torch.rand(n, 3, generator=g), torch.eye(4)[None], K, 32, 32)
d, i = splatkit.knn(torch.rand(500, 3, generator=g), 4)
print(float(img.sum()) > 0)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout == "True\n" and r.stderr == "", (r.stdout, r.stderr)
