"""The package's layering (docs/architecture.md): imports point one way, and each module says what
it holds and what it may import.

Every import of the package is read from the source (function-level ones included, as the lazy
imports that hid the old graph <-> model and train -> score -> train circles), without importing
anything.
"""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "dglmapsparse"
MAX_LINES = 450

# Bottom to top. A module may import its own layer (without a circle) and those below it, never
# one above: kapture I/O -> stages on kapture folders -> graph schema -> graph and model ->
# sampling and checkpoints -> scoring -> selection and labels -> training -> command line.
LAYERS = [
    ["io_utils", "config", "devices", "distributed"],
    ["kapture_io"],
    ["pairs", "kcover", "triangulate", "localize_reference", "localize", "sparsify", "evaluate", "synth", "plot_world"],
    ["schema"],
    ["graph", "model", "losses"],
    ["sampler", "checkpoint"],
    ["score"],
    ["select_points", "labels", "validation"],
    ["train"],
    ["cli", "__main__"],
]


def modules():
    """{dotted name relative to the package ('localize.ransac', 'kapture_io'): path}."""
    found = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(PACKAGE).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if parts:
            found[".".join(parts)] = path
    return found


MODULES = modules()


def package_imports(name, path):
    """The package modules ``name`` imports (dotted, relative to the package), at any depth."""
    is_package = path.name == "__init__.py"
    here = name.split(".") if is_package else name.split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names if a.name.split(".")[0] == "dglmapsparse"]
            found |= {".".join(t.split(".")[1:]) for t in targets}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            elif (node.module or "").split(".")[0] == "dglmapsparse":
                module = ".".join(node.module.split(".")[1:])
            else:
                continue
            for alias in node.names:  # `from . import graph` imports a module, `from .graph import X` a name
                sub = f"{module}.{alias.name}" if module else alias.name
                found.add(sub if sub in MODULES else module)
    return {m for m in found if m and m != name}


GRAPH = {name: package_imports(name, path) for name, path in MODULES.items()}


def top(name):
    return name.split(".")[0]


def layer_of(name):
    for i, layer in enumerate(LAYERS):
        if top(name) in layer:
            return i
    raise AssertionError(f"{name} is in no layer of LAYERS: place it")


def test_the_import_walk_sees_lazy_and_relative_imports():
    assert "kapture_io" in GRAPH["graph"]  # a function-level `from . import kapture_io`
    assert "triangulate" in GRAPH["synth"]  # a function-level `from .. import triangulate as tri`
    assert {"localize.inputs", "localize.matching"} <= GRAPH["localize.ransac"]
    assert "kapture_io.observations_text" in GRAPH["kapture_io.observations"]


def test_no_import_circle():
    state, cycle = {}, []

    def visit(node, stack):
        state[node] = "open"
        for nxt in sorted(GRAPH[node]):
            if state.get(nxt) == "open":
                cycle.extend(stack[stack.index(nxt) :] + [node, nxt] if nxt in stack else [node, nxt])
                return True
            if nxt not in state and visit(nxt, stack + [node]):
                return True
        state[node] = "done"
        return False

    for name in sorted(GRAPH):
        if name not in state and visit(name, []):
            break
    assert not cycle, f"import circle: {' -> '.join(dict.fromkeys(cycle))}"


def test_imports_point_down_the_layers():
    upward = [
        f"{name} (layer {layer_of(name)}) imports {target} (layer {layer_of(target)})"
        for name, targets in GRAPH.items()
        for target in targets
        if layer_of(target) > layer_of(name)
    ]
    assert not upward, "\n".join(upward)


def declared_imports(name, path):
    doc = ast.get_docstring(ast.parse(path.read_text())) or ""
    paragraphs = [" ".join(p.split()) for p in doc.split("\n\n") if p.startswith("May import:")]
    assert len(paragraphs) == 1, f"{path}: its docstring needs one paragraph 'May import: ...'"
    text = paragraphs[0][len("May import:") :].strip().rstrip(".")
    if text == "nothing of the package":
        return set()
    declared = set()
    # "a, b; within localize: inputs, matching" names package modules, then the subpackage's own
    for part in text.split(";"):
        within = re.match(r"\s*within (\w+):(.*)", part)
        names = (within.group(2) if within else part).split(",")
        prefix = f"{within.group(1)}." if within else ""
        declared |= {prefix + n.strip() for n in names if n.strip()}
    return declared


@pytest.mark.parametrize("name", sorted(MODULES))
def test_module_docstring_says_what_it_may_import(name):
    path = MODULES[name]
    doc = ast.get_docstring(ast.parse(path.read_text()))
    assert doc and len(doc.split()) >= 8, f"{path}: a docstring saying what it holds"
    declared = declared_imports(name, path)
    undeclared = {t for t in GRAPH[name] if not any(t == d or t.startswith(d + ".") for d in declared)}
    assert not undeclared, f"{path} imports {sorted(undeclared)}, which its 'May import:' line does not name"
    unknown = {d for d in declared if d not in MODULES}
    assert not unknown, f"{path}: 'May import:' names {sorted(unknown)}, which are not modules of the package"


@pytest.mark.parametrize("path", sorted([*PACKAGE.rglob("*.py"), *(ROOT / "experiments").glob("*.py")]))
def test_module_size(path):
    n = len(path.read_text().splitlines())
    assert n <= MAX_LINES, f"{path.relative_to(ROOT)}: {n} lines (at most {MAX_LINES}: split it along its seams)"


@pytest.mark.parametrize("path", sorted((ROOT / "experiments").glob("*.py")))
def test_experiment_docstring_says_what_it_may_import(path):
    doc = ast.get_docstring(ast.parse(path.read_text())) or ""
    assert len(doc.split()) >= 8, f"{path}: a docstring saying what it holds"
    assert any(line.startswith("May import:") for line in doc.splitlines()), f"{path}: a 'May import:' line"


def test_public_names_stay_where_users_import_them():
    import dglmapsparse.kapture_io as kapture_io
    import dglmapsparse.localize as localize
    import dglmapsparse.model as model
    import dglmapsparse.synth as synth
    import dglmapsparse.train as train

    for mod in (kapture_io, localize, synth):
        missing = [n for n in mod.__all__ if not hasattr(mod, n)]
        assert not missing, f"{mod.__name__}.__all__ names {missing}, which it lacks"
    assert {"load_map", "read_image_features", "write_kapture", "read_map_kapture"} <= set(kapture_io.__all__)
    assert {"localize", "main", "run", "add_arguments", "LocalizeConfig", "mutual_matches"} <= set(localize.__all__)
    assert {"main", "generate_slice", "WorldConfig", "PRESETS", "CLASSES"} <= set(synth.__all__)
    assert model.INPUTS and model.scoring_inputs and model.knn_table and train.model_from_checkpoint
