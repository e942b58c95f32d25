"""The layers of the house (docs/architecture.md), read from the source: megapose_core imports no ROS, each
layer imports only the ones below it, and no module imports itself back through others. Every import
counts, also the ones inside functions and ``importlib.import_module("...")`` with a literal name."""
import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("megapose_core", "megapose_ros", "msg_adapters")
ROS_ROOTS = ("rclpy", "rcl_interfaces", "builtin_interfaces", "rosidl_runtime_py", "rosidl_parser", "launch",
             "launch_ros", "tf2_ros", "cv_bridge", "message_filters", "megapose_ros", "msg_adapters")

# Layers of megapose_core, bottom up: a module may import its own layer and the ones below.
LAYERS = [
    ("base", ["geometry", "meshes", "hypotheses", "runtime", "openmp_env", "examples", "object_symmetries",
              "views", "rendering", "visualization", "data"]),
    ("estimation", ["estimation"]),
    ("models", ["models", "inference", "geometric"]),   # the models, side by side: checked apart below
    ("choice", ["estimators"]),
    ("tools", ["evaluation", "training", "benchmarks", "cli"]),
]


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in (REPO / package).rglob("*.py"):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    """Every module ``name`` imports (absolute names; a ``from X import y`` of a submodule y is X.y)."""
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                found.add(sub if sub in MODULES else target)
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            found.add(node.args[0].value)
    return found


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _is_ros(module: str) -> bool:
    root = module.split(".")[0]
    return root in ROS_ROOTS or root.endswith(("_msgs", "_srvs"))


def test_megapose_core_imports_no_ros():
    bad = {name: sorted(m for m in deps if _is_ros(m)) for name, deps in GRAPH.items()
           if name.startswith("megapose_core")}
    assert {k: v for k, v in bad.items() if v} == {}


def _layer(module: str) -> int | None:
    parts = module.split(".")
    if parts[0] != "megapose_core" or len(parts) < 2:
        return None
    for i, (_, members) in enumerate(LAYERS):
        if parts[1] in members:
            return i
    raise AssertionError(f"{module} is in no layer of LAYERS: add it")


def test_no_import_from_a_lower_layer_to_a_higher_one():
    bad = []
    for name, deps in GRAPH.items():
        own = _layer(name)
        if own is None:
            continue
        for dep in deps:
            layer = _layer(dep)
            if layer is not None and layer > own:
                bad.append(f"{name} -> {dep}")
    assert bad == []


@pytest.mark.parametrize("model, other", [("inference", "geometric"), ("geometric", "inference"),
                                          ("geometric", "models"), ("models", "geometric"),
                                          ("models", "inference")])
def test_the_models_do_not_import_each_other(model, other):
    bad = [f"{n} -> {d}" for n, deps in GRAPH.items() if n.startswith(f"megapose_core.{model}")
           for d in deps if d.startswith(f"megapose_core.{other}")]
    assert bad == []


def test_inference_holds_only_the_network_pipeline():
    names = sorted(p.stem for p in (REPO / "megapose_core" / "inference").glob("*.py"))
    assert names == ["__init__", "estimator", "icp", "network_inputs", "stages"]


def test_no_import_circle():
    """Tarjan's strongly connected components over the import graph of the three packages."""
    index, low, on_stack, stack, cycles = {}, {}, set(), [], []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in GRAPH.get(v, ()):
            if w not in GRAPH:
                continue
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1 or v in GRAPH[v]:
                cycles.append(sorted(component))

    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    assert cycles == []
