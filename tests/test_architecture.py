"""The house's plan (docs/architecture.md), read from the imports: layers, no cycle, who may load the devkit.

Every import counts, at module level or inside a function: an import inside a function hides a
dependency from a reader, not from this test.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# Each side's layers, bottom up: a module may import its own package and the layers below it, never above.
LAYERS = {
    "capsprep.pipeline": [
        {"capsprep.pipeline", "capsprep.pipeline.config", "capsprep.pipeline.errors", "capsprep.pipeline.splits",
         "capsprep.pipeline.geometry", "capsprep.pipeline.progress", "capsprep.pipeline.layers",
         "capsprep.pipeline.options", "capsprep.pipeline.paths"},  # shared
        {"capsprep.pipeline.store"},
        {"capsprep.pipeline.devkit"},
        {"capsprep.pipeline.maps"},
        {"capsprep.pipeline.stages"},
        {"capsprep.pipeline.tools", "capsprep.pipeline.synth"},
        {"capsprep.pipeline.cli"},
    ],
    "capsprep.train": [
        {"capsprep.train", "capsprep.train.config", "capsprep.train.metrics"},  # shared: configs, profiles, ADE / FDE
        {"capsprep.train.data"},
        {"capsprep.train.models"},
        {"capsprep.train.engine"},
        {"capsprep.train.eval"},
        {"capsprep.train.experiments"},
        {"capsprep.train.cli"},
    ],
}
# what the trainer may use of the pipeline: the shared modules (the layers' names and colours among them) and
# the store (readers, layout, atomic writes, locks) - never a stage, the devkit door or the rasteriser (cv2):
# where the agent sits in a chunk is in the store's attributes
TRAIN_MAY_USE = LAYERS["capsprep.pipeline"][0] | {"capsprep.pipeline.store"}
# ... with one exception: the challenge table scores the experiments' submissions with the devkit's metrics
TRAIN_EXCEPTIONS = {("capsprep.train.experiments.challenge_table", "capsprep.pipeline.devkit.challenge")}
# the modules that import nuscenes-devkit itself
DEVKIT_USERS = {"capsprep.pipeline.devkit", "capsprep.pipeline.stages.baselines",
                "capsprep.pipeline.stages.input_representation", "capsprep.pipeline.synth.dataroot",
                "capsprep.train.models.devkit_models"}


def module_name(path: Path) -> str:
    """The installed name: the repository's pipeline/ and train/ are capsprep.pipeline and capsprep.train."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(["capsprep"] + (parts[:-1] if parts[-1] == "__init__" else parts))


def import_graph() -> dict[str, set[str]]:
    """module -> every module it imports (project modules by their full name, others by their top package)."""
    files = {module_name(p): p for pkg in ("pipeline", "train") for p in (ROOT / pkg).rglob("*.py")}
    graph = {}
    for mod, path in files.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: from the module's own package upwards
                    package = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
                    base = ".".join(package[:len(package) - node.level + 1] + ([base] if base else []))
                for alias in node.names:
                    full = f"{base}.{alias.name}"
                    deps.add(full if full in files else base)
            elif isinstance(node, ast.Import):
                deps.update(alias.name for alias in node.names)
        graph[mod] = {d if d in files else _outside(d) for d in deps} - {mod}
    return graph


def _outside(dep: str) -> str:
    """A module that is not a file of pipeline/ or train/, by its package: capsprep.schemas, capsprep, numpy..."""
    parts = dep.split(".")
    return ".".join(parts[:2]) if parts[0] == "capsprep" else parts[0]


def side_of(mod: str) -> str:
    return ".".join(mod.split(".")[:2])  # capsprep.pipeline or capsprep.train


def layer_of(mod: str) -> int | None:
    side = side_of(mod)
    for i, layer in enumerate(LAYERS[side]):
        if any(mod == p or mod.startswith(p + ".") for p in layer if p != side) or mod == side and i == 0:
            return i
    return None


def package_of(mod: str) -> str:
    return ".".join(mod.split(".")[:3])


def upward_imports(side: str) -> list[str]:
    """Every import of a module of `side` that reaches a layer of its side at or above its own (but its own
    package, and the shared layer 0)."""
    upward = []
    for mod, deps in import_graph().items():
        if not mod.startswith(side):
            continue
        me = layer_of(mod)
        assert me is not None, f"{mod} is in no layer of docs/architecture.md"
        for dep in deps:
            if dep.startswith(side) and package_of(dep) != package_of(mod) and layer_of(dep) >= me \
                    and layer_of(dep) != 0:
                upward.append(f"{mod} -> {dep}")
    return sorted(upward)


def test_every_pipeline_module_sits_in_one_layer_and_imports_only_its_own_package_and_the_layers_below():
    assert upward_imports("capsprep.pipeline") == []


def test_every_trainer_module_sits_in_one_layer_and_imports_only_its_own_package_and_the_layers_below():
    assert upward_imports("capsprep.train") == []


def test_the_pipeline_never_imports_the_trainer():
    assert sorted(f"{m} -> {d}" for m, ds in import_graph().items() if m.startswith("capsprep.pipeline")
                  for d in ds if d.startswith("capsprep.train")) == []


def test_the_trainer_uses_only_the_pipelines_shared_modules_store_and_rasteriser():
    graph = import_graph()
    bad = sorted(f"{mod} -> {dep}" for mod, deps in graph.items() if mod.startswith("capsprep.train")
                 for dep in deps if dep.startswith("capsprep.pipeline") and (mod, dep) not in TRAIN_EXCEPTIONS
                 and not any(dep == p or dep.startswith(p + ".") for p in TRAIN_MAY_USE))
    assert bad == []


def test_there_is_no_import_cycle():
    graph = import_graph()
    state: dict[str, int] = {}  # 1: on the path, 2: done

    def visit(mod: str, path: list[str]) -> None:
        state[mod] = 1
        for dep in sorted(graph.get(mod, ())):
            if dep not in graph:
                continue
            assert state.get(dep) != 1, "cycle: " + " -> ".join(path[path.index(dep):] + [dep])
            if dep not in state:
                visit(dep, path + [dep])
        state[mod] = 2

    for mod in sorted(graph):
        if mod not in state:
            visit(mod, [mod])


def test_only_the_devkit_door_the_stages_that_run_a_devkit_model_and_table_twos_networks_load_nuscenes():
    def allowed(mod: str) -> bool:
        return any(mod == u or mod.startswith(u + ".") for u in DEVKIT_USERS)

    users = {mod for mod, deps in import_graph().items() if "nuscenes" in deps}
    assert sorted(m for m in users if not allowed(m)) == []
    assert sorted(u for u in DEVKIT_USERS if not any(allowed(m) and (m == u or m.startswith(u + ".")) for m in users)) \
        == []  # the list names no module that no longer needs the devkit


def test_every_import_of_ours_goes_through_the_capsprep_namespace():
    # pipeline, train and schemas are folders of the repository, not packages of the user's environment: a
    # user's own train.py or pipeline.py must neither shadow them nor be shadowed (issue 33)
    old = {"pipeline", "train", "schemas"}
    for folder in ("pipeline", "train", "schemas", "tests", "bench", "capsprep"):
        for path in (ROOT / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                names = ([node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else
                         [a.name for a in node.names] if isinstance(node, ast.Import) else [])
                bad = [n for n in names if n.split(".")[0] in old]
                assert not bad, f"{path.relative_to(ROOT)} imports {bad[0]}: import capsprep.{bad[0]}"


def test_the_rule_catches_an_upward_import_and_a_cycle(tmp_path, monkeypatch):
    # the checks above can fail: a store module that imports a stage is upward, and a pair that import each
    # other is a cycle
    graph = import_graph()
    atomic, registry = "capsprep.pipeline.store.atomic", "capsprep.train.models.registry"
    graph[atomic] = graph[atomic] | {"capsprep.pipeline.stages.render"}
    graph[registry] = graph[registry] | {"capsprep.train.engine.fit"}
    monkeypatch.setattr(__import__(__name__, fromlist=["x"]), "import_graph", lambda: graph)
    import pytest

    assert upward_imports("capsprep.pipeline") == [f"{atomic} -> capsprep.pipeline.stages.render"]
    assert upward_imports("capsprep.train") == [f"{registry} -> capsprep.train.engine.fit"]
    with pytest.raises(AssertionError, match="cycle"):
        test_there_is_no_import_cycle()
