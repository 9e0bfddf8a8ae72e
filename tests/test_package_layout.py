"""The package's structure: no import cycles, no module reaching into another's private names, every module
importable without TensorFlow, and the import paths that issues and docs named (aliases) still resolving to the
objects they name today."""
from __future__ import annotations

import ast
import importlib
import json
import subprocess
import sys
from pathlib import Path
from typing import Dict, List, Set, Tuple

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "mtr_kinematic"

#: Imports from a module of the package back to one of its own ancestor packages that run only inside a function
#: (so never while the ancestor is being imported). Every other edge of the import graph must keep it acyclic.
ALLOWED_BACK_EDGES = {
    ("mtr_kinematic.backbone.model", "mtr_kinematic.backbone"):
        "MotionTransformer looks up the ENCODERS / DECODERS registries of its package at build time",
}


def _modules() -> Dict[str, Tuple[Path, bool]]:
    """``dotted name -> (file, is a package)`` for every module of the package."""
    out = {}
    for f in sorted(PACKAGE.rglob("*.py")):
        parts = list(f.relative_to(REPO).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        out[".".join(parts[:-1] if is_pkg else parts)] = (f, is_pkg)
    return out


def _imported_names(node: ast.AST, module: str, is_pkg: bool, modules: Dict) -> List[Tuple[str, str]]:
    """``[(target module, imported name or '')]`` of one import statement (relative imports resolved)."""
    if isinstance(node, ast.Import):
        return [(alias.name, "") for alias in node.names]
    if not isinstance(node, ast.ImportFrom):
        return []
    if node.level:
        base = (module if is_pkg else module.rpartition(".")[0]).split(".")
        base = base[: len(base) - node.level + 1]
        source = ".".join(base + ([node.module] if node.module else []))
    else:
        source = node.module or ""
    return [(f"{source}.{a.name}" if f"{source}.{a.name}" in modules else source, a.name) for a in node.names]


def _import_graph() -> Dict[str, Set[str]]:
    """Module -> the package's modules it imports anywhere in its file (top level and inside functions)."""
    modules = _modules()
    graph: Dict[str, Set[str]] = {name: set() for name in modules}
    for name, (path, is_pkg) in modules.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            for target, _ in _imported_names(node, name, is_pkg, modules):
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                if target and target != name and (name, target) not in ALLOWED_BACK_EDGES:
                    graph[name].add(target)
    return graph


def _cycles(graph: Dict[str, Set[str]]) -> List[List[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: Dict[str, int] = {}
    low: Dict[str, int] = {}
    stack: List[str] = []
    on_stack: Set[str] = set()
    out: List[List[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_import_graph_is_acyclic():
    graph = _import_graph()
    assert "mtr_kinematic.data.synthetic.city" in graph and graph["mtr_kinematic.data.synthetic.generator"]
    assert _cycles(graph) == []


def test_the_cycle_finder_finds_a_cycle():
    """The control: the finder reports a two-module and a three-module cycle, and nothing in a chain."""
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": {"a"}}) == [["a", "b"]]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []


def test_the_allowed_back_edges_are_still_there():
    """Each exemption names an import that exists (a stale one would hide nothing, but says something false)."""
    modules = _modules()
    for importer, target in ALLOWED_BACK_EDGES:
        path, is_pkg = modules[importer]
        found = {t for node in ast.walk(ast.parse(path.read_text(encoding="utf-8")))
                 for t, _ in _imported_names(node, importer, is_pkg, modules)}
        assert target in found, (importer, target)


def _private_name_uses() -> List[str]:
    """``file:line`` of every ``from mtr_kinematic.x import _name`` and every ``x._name`` on a module of the package."""
    modules = _modules()
    offences = []
    for name, (path, is_pkg) in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        module_aliases = set()  # local names bound to a module of the package: `import a.b as c`, `from a import b`
        for node in ast.walk(tree):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            for alias, (target, imported) in zip(node.names, _imported_names(node, name, is_pkg, modules)):
                if not target.startswith("mtr_kinematic"):
                    continue
                if imported.startswith("_") and not imported.startswith("__"):
                    offences.append(f"{path.relative_to(REPO)}:{node.lineno} imports {target}.{imported}")
                is_module = target in modules and (target.endswith("." + imported) if imported else alias.asname)
                if is_module:
                    module_aliases.add(alias.asname or alias.name)
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in module_aliases
                    and node.attr.startswith("_") and not node.attr.startswith("__")):
                offences.append(f"{path.relative_to(REPO)}:{node.lineno} uses {node.value.id}.{node.attr}")
    return offences


def test_no_module_imports_another_modules_private_names():
    """What one module needs from another has a public name (``synthetic_city`` once used about 25 private names of
    ``synthetic`` through ``_s._name``)."""
    assert _private_name_uses() == []


_EVERY_MODULE = r"""
import importlib, json, pkgutil, sys
import mtr_kinematic
names = ["mtr_kinematic"] + sorted(m.name for m in pkgutil.walk_packages(mtr_kinematic.__path__, "mtr_kinematic."))
failed = {}
for name in names:
    try:
        importlib.import_module(name)
    except Exception as err:  # noqa: BLE001 - reported
        failed[name] = f"{type(err).__name__}: {err}"
print(json.dumps({"names": names, "failed": failed, "tensorflow": "tensorflow" in sys.modules}))
"""


def test_every_module_imports_in_a_fresh_interpreter_without_tensorflow():
    proc = subprocess.run([sys.executable, "-c", _EVERY_MODULE], cwd=REPO, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert sorted(report["names"]) == sorted(_modules()) and report["failed"] == {}
    assert not report["tensorflow"], "a module imports TensorFlow at import time"


@pytest.mark.parametrize("code", [
    "import mtr_kinematic",
    "import mtr_kinematic.data.tfrecord",
    "import mtr_kinematic.data.synthetic",
    "import mtr_kinematic.testing",
    "import mtr_kinematic.data as d, mtr_kinematic.data.dataset, mtr_kinematic.data.intention_points; d.DATASETS",
    "import mtr_kinematic.evaluation as e; e.evaluate_predictions, e.write_submission, e.calibration_metrics; "
    "import mtr_kinematic.evaluation.tables",
    "import mtr_kinematic.backbone",
    "import mtr_kinematic.kinematics",
], ids=["package", "tfrecord", "synthetic", "testing", "data", "evaluation", "backbone", "kinematics"])
def test_entry_points_do_not_import_tensorflow(code):
    """What users import without TensorFlow installed (it is needed for the official metrics only); the one place
    this is checked per entry point (the test above checks every module together)."""
    probe = f"import sys\n{code}\nassert 'tensorflow' not in sys.modules, 'tensorflow imported'"
    proc = subprocess.run([sys.executable, "-c", probe], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr


# ------------------------------------------------------------------------------------------- kept import paths
ALIASES = [  # (old module, name, the module that holds it now)
    ("mtr_kinematic.data.synthetic_city", "MotionRealism", "mtr_kinematic.data.synthetic.realism"),
    ("mtr_kinematic.data.synthetic_city", "REALISM_LEVELS", "mtr_kinematic.data.synthetic.realism"),
    ("mtr_kinematic.data.synthetic_city", "SCENE_RANGES", "mtr_kinematic.data.synthetic.city"),
    ("mtr_kinematic.data.synthetic_city", "MIN_TRACKS", "mtr_kinematic.data.synthetic.city"),
    ("mtr_kinematic.data.synthetic_city", "MAX_TRACKS", "mtr_kinematic.data.synthetic.city"),
    ("mtr_kinematic.data.synthetic_city", "generate_city_scenario", "mtr_kinematic.data.synthetic.city"),
    ("mtr_kinematic.data.synthetic_city", "build_city", "mtr_kinematic.data.synthetic.city_network"),
    ("mtr_kinematic.data.synthetic", "generate_scenario", "mtr_kinematic.data.synthetic.generator"),
    ("mtr_kinematic.data.synthetic", "write_synthetic_shards", "mtr_kinematic.data.synthetic.shards"),
    ("mtr_kinematic.data.synthetic", "shard_file_names", "mtr_kinematic.data.synthetic.shards"),
    ("mtr_kinematic.data.synthetic", "scenario_id_for", "mtr_kinematic.data.synthetic.proto_writer"),
    ("mtr_kinematic.data.synthetic", "PRESETS", "mtr_kinematic.data.synthetic.constants"),
    ("mtr_kinematic.data.synthetic", "SPLITS", "mtr_kinematic.data.synthetic.constants"),
    ("mtr_kinematic.data.synthetic", "MAX_ACCEL", "mtr_kinematic.data.synthetic.constants"),
    ("mtr_kinematic.testing", "make_random_batch", "mtr_kinematic.testing.batches"),
    ("mtr_kinematic.testing", "num_agent_attributes", "mtr_kinematic.testing.batches"),
    ("mtr_kinematic.testing", "MAP_TYPE_IDS", "mtr_kinematic.testing.batches"),
    ("mtr_kinematic.testing", "write_random_intention_points", "mtr_kinematic.testing.intention_points"),
    ("mtr_kinematic.evaluation.synthetic_results", "synthetic_result", "mtr_kinematic.testing.results"),
    ("mtr_kinematic.evaluation.synthetic_results", "synthetic_track", "mtr_kinematic.testing.results"),
    ("mtr_kinematic.evaluation.synthetic_results", "synthetic_predictions", "mtr_kinematic.testing.results"),
    ("mtr_kinematic.registry", "register_all", "mtr_kinematic.plugin"),
    ("mtr_kinematic.registry", "register_portable", "mtr_kinematic.plugin"),
    ("mtr_kinematic.registry", "register_upstream", "mtr_kinematic.plugin"),
    ("mtr_kinematic.utils.registry", "Registry", "mtr_kinematic.utils.class_registry"),
]


@pytest.mark.parametrize("old,name,home", ALIASES, ids=lambda v: str(v).rsplit(".", 1)[-1])
def test_old_import_paths_give_the_same_objects(old, name, home):
    assert getattr(importlib.import_module(old), name) is getattr(importlib.import_module(home), name)


def test_the_registry_alias_shares_the_plugin_modules_state():
    """``mtr_kinematic.registry.KinematicMTRDecoder`` (made on first access) and the import hook are the plugin's."""
    import mtr_kinematic.backbone as backbone
    import mtr_kinematic.plugin as plugin
    import mtr_kinematic.registry as registry

    assert registry._hook is plugin._hook
    assert registry.KinematicMTRDecoder is plugin.KinematicMTRDecoder is backbone.DECODERS["KinematicMTRDecoder"]
    with pytest.raises(AttributeError, match="no attribute 'nothing_here'"):
        registry.nothing_here  # noqa: B018


def test_both_intention_point_loaders_read_one_file_alike(tmp_path):
    """The decoder's call form ``(path, object_types) -> (types, Q, 2)`` is the data module's loader, stacked."""
    import numpy as np
    import torch

    from mtr_kinematic.backbone.motion_decoder import load_intention_points as decoder_form
    from mtr_kinematic.data.intention_points import load_intention_points
    from mtr_kinematic.testing import write_random_intention_points

    path = write_random_intention_points(tmp_path / "ip.pkl", seed=4, num_points=16)
    table = load_intention_points(path, num_points=16)
    stacked = decoder_form(path, ["TYPE_CYCLIST", "TYPE_VEHICLE"])
    assert stacked.shape == (2, 16, 2) and stacked.dtype == torch.float32
    np.testing.assert_array_equal(stacked.numpy(), np.stack([table["TYPE_CYCLIST"], table["TYPE_VEHICLE"]]).astype(
        np.float32))
    with pytest.raises(ValueError, match=r"MOTION_DECODER\.INTENTION_POINTS_FILE: .*ip\.pkl: missing key\(s\) "
                                         r"\['TYPE_BUS'\]"):
        decoder_form(path, ["TYPE_BUS"])
    with pytest.raises(KeyError, match="TYPE_BUS"):  # the same error, as the data module's callers catch it
        load_intention_points(path, num_points=16, object_types=["TYPE_BUS"])
