"""The house drawn from the imports: layers with no arrow up, no import cycle, a world without torch.

Layers, bottom to top (docs/layout.md):
    base       stplug.version, stplug.conventions, stplug.savgol, stplug.utils   (import nothing of stplug above)
    core       the adapter: stplug.tap ... stplug.model, losses, training, toys  (base only)
    sim        the embedded world, stplug.sim                                     (base only: numpy, no torch)
    backbones  stplug.backbones.*       (base, sim, and the core's training loop; never the adapter's layers)
    adapters   stplug.adapters.*        (anything below, and the recipes' Backbone record)
    recipes    stplug.recipes.*, python -m stplug   (everything, but no backbone by name)
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = {"stplug": ROOT / "stplug", "stplug.backbones": ROOT / "backbones", "stplug.adapters": ROOT / "adapters"}
BASE = ("stplug.version", "stplug.conventions", "stplug.savgol", "stplug.utils")
BACKBONE_MAY_USE_FROM_CORE = (
    "stplug.training.loop",
    "stplug.training.schedule",
    "stplug.training.phase1",
    "stplug.training.devices",
)
ADAPTER_LAYERS = ("stplug.decoder", "stplug.fusion", "stplug.st_adapter")


def _module_name(package: str, root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join([package, *parts])


def _modules() -> dict[str, Path]:
    out = {}
    for package, root in SOURCES.items():
        for path in root.rglob("*.py"):
            name = _module_name(package, root, path)
            if package == "stplug" and (name.startswith("stplug.backbones") or name.startswith("stplug.adapters")):
                continue
            out[name] = path
    return out


MODULES = _modules()


def _is_type_checking(node: ast.If) -> bool:
    return isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"


def imports_of(name: str) -> set[str]:
    """Every stplug module ``name`` imports anywhere in its source (but under ``if TYPE_CHECKING``)."""
    path = MODULES[name]
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            found.add(base)
            found.update(f"{base}.{a.name}" for a in node.names)  # "from . import files" names a module
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text()))
    # A module's own packages are initialised before it whatever it imports: not an edge.
    return {m for m in found if m in MODULES and m != name and not name.startswith(m + ".")}


def layer(name: str) -> str:
    if name.startswith(BASE):
        return "base"
    if name.startswith("stplug.sim"):
        return "sim"
    if name.startswith("stplug.backbones"):
        return "backbones"
    if name.startswith("stplug.adapters"):
        return "adapters"
    if name.startswith("stplug.recipes") or name == "stplug.__main__":
        return "recipes"
    return "core"


ALLOWED = {
    "base": {"base"},
    "core": {"base", "core"},
    "sim": {"base", "sim"},
    "backbones": {"base", "sim", "backbones", "core"},  # core: only BACKBONE_MAY_USE_FROM_CORE, checked below
    "adapters": {"base", "core", "sim", "backbones", "adapters", "recipes"},  # recipes: only the registry
    "recipes": {"base", "core", "sim", "recipes"},
}


@pytest.mark.parametrize("name", sorted(MODULES))
def test_no_module_imports_a_layer_above_its_own(name: str) -> None:
    mine = layer(name)
    for target in sorted(imports_of(name)):
        assert layer(target) in ALLOWED[mine], f"{name} ({mine}) imports {target} ({layer(target)})"
        if mine == "backbones" and layer(target) == "core":
            assert target.startswith(BACKBONE_MAY_USE_FROM_CORE), f"backbone module {name} imports {target}"
        if mine == "adapters" and layer(target) == "recipes":
            assert target == "stplug.recipes.backbone", f"adapter module {name} imports {target}"


def test_no_backbone_module_imports_the_adapters_layers() -> None:
    offenders = {
        name: sorted(t for t in imports_of(name) if t.startswith(ADAPTER_LAYERS))
        for name in MODULES
        if layer(name) == "backbones"
    }
    assert not any(offenders.values()), offenders
    assert any(layer(n) == "backbones" for n in MODULES)  # the check saw the bundled backbone


def test_the_import_graph_has_no_cycle() -> None:
    graph = {name: imports_of(name) for name in MODULES}
    state: dict[str, int] = {}  # 1 visiting, 2 done
    path: list[str] = []

    def walk(node: str) -> None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                raise AssertionError("import cycle: " + " -> ".join(path[path.index(nxt) :] + [nxt]))
            if nxt not in state:
                walk(nxt)
        path.pop()
        state[node] = 2

    for name in sorted(graph):
        if name not in state:
            walk(name)
    assert "stplug.adapter_files" in graph["stplug.model"] and "stplug.model" not in graph["stplug.adapter_files"]


def test_the_graph_reader_sees_relative_and_function_level_imports() -> None:
    assert "stplug.sim.world" in imports_of("stplug.sim.metrics.score")  # from ..world import Rollout
    assert "stplug.adapter_files" in imports_of("stplug.model")  # from . import adapter_files
    assert "stplug.recipes.backbone" in imports_of("stplug.recipes.cli")  # inside a function


def _fresh(code: str) -> str:
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def test_the_world_imports_without_torch() -> None:
    code = (
        "import sys, stplug.sim, stplug.sim.metrics, stplug.sim.report, stplug.sim.baseline_eval; "
        "print('torch' in sys.modules)"
    )
    assert _fresh(code) == "False"


def test_import_stplug_loads_the_core_lazily() -> None:
    assert _fresh("import sys, stplug; print('torch' in sys.modules)") == "False"
    assert (
        _fresh("import stplug; print(stplug.STConfig.__module__, stplug.losses.__name__)")
        == "stplug.config stplug.losses"
    )


def test_lazy_names_are_the_functions_not_their_modules() -> None:
    code = (
        "import stplug, stplug.training; import stplug.training.finetuning, stplug.training.loop; "
        "print(callable(stplug.finetune), callable(stplug.training.finetune), stplug.attach.__module__, "
        "stplug.load_adapter.__module__)"
    )
    assert _fresh(code) == "True True stplug.model stplug.model"


def test_the_world_does_not_import_commonroad_io_until_a_file_is_opened() -> None:
    code = (
        "import sys, stplug.sim, stplug.sim.commonroad, stplug.sim.baseline_eval; "
        "print(any(m == 'commonroad' or m.startswith('commonroad.') for m in sys.modules), 'torch' in sys.modules)"
    )
    assert _fresh(code) == "False False"
