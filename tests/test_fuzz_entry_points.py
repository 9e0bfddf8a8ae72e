"""Every entry point fuzzed (hypothesis): config files and ``--set``, the ``KINEMATICS`` block, ``result.pkl`` for
``tools/evaluate.py`` and ``tools/make_submission.py``, scene pickles and info files for the dataset, TFRecords for
``tools/preprocess_waymo.py``.

Each input must end in a clean outcome: accepted, or one error line naming the file, key or field with exit code 2
(``preprocess_waymo.py``: its documented partial success, exit code 1, every good record written and the bad
ones listed), never a traceback, a hang (each call runs under an alarm) or a half-written file. The default
suite tries a few dozen inputs per entry point; ``-m slow`` runs the same properties on many more. The counts
of a run are printed at its end (tests/conftest.py).
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import pickle
import shutil
import signal
import sys

import numpy as np
import pytest
import yaml
from easydict import EasyDict
from fault_report import record
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from mtr_kinematic.config import ConfigError, cfg_from_list, load_config
from mtr_kinematic.testing.launchers import CFG, REPO_ROOT, make_workspace, train_args

sys.path.insert(0, str(REPO_ROOT / "tools"))
import evaluate as evaluate_tool  # noqa: E402
import make_submission as submission_tool  # noqa: E402
import preprocess_waymo as preprocess_tool  # noqa: E402

FAST = settings(deadline=None, suppress_health_check=list(HealthCheck))


@pytest.fixture(scope="module")
def meta(tmp_path_factory):
    """The example META with the parameter count (the tool asks for it or a checkpoint before reading result.pkl)."""
    path = tmp_path_factory.mktemp("meta") / "meta.yaml"
    fields = yaml.safe_load((REPO_ROOT / "cfgs" / "submission_meta_example.yaml").read_text())
    path.write_text(yaml.safe_dump(dict(fields, num_model_parameters="2.1M")))
    return path


#: a checkout with data/waymo would let an accepted config start training: point it elsewhere then
NO_REAL_DATA = ["--set", "DATA_CONFIG.DATA_ROOT", "/nonexistent/mtrk_fuzz"] if (REPO_ROOT / "data").exists() else []
ALARM_S = 120


@contextlib.contextmanager
def no_hang(seconds: int = ALARM_S):
    """Fail (instead of hanging) when the block runs longer than ``seconds``."""

    def fire(signum, frame):
        raise TimeoutError(f"no result after {seconds} s: a hang")

    previous = signal.signal(signal.SIGALRM, fire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def run_main(main, argv):
    """``main(argv)`` in this process: (exit code, stdout, stderr lines); a traceback or a hang fails the test."""
    out, err = io.StringIO(), io.StringIO()
    with no_hang(), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse
            rc = exc.code
    text = err.getvalue()
    assert "Traceback" not in text, text[-3000:]
    return rc, out.getvalue(), [ln for ln in text.strip().splitlines() if ln.strip()]


def one_error_line(lines, prog: str, *names: str) -> str:
    """The stderr of a refused input: its last line is ``<prog>: error: ...`` naming one of ``names``."""
    assert lines, "no error message"
    last = lines[-1]
    assert last.startswith(f"{prog}: error: "), lines[-5:]
    assert any(str(n) in last for n in names), (names, last)
    return last


# ============================================================================================ strategies
SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**6), 10**6),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
)
JUNK = st.recursive(
    SCALARS,
    lambda inner: st.one_of(st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=6,
)
REAL_CFG_TEXT = (REPO_ROOT / "cfgs" / "waymo" / "_base_" / "mtr_2m.yaml").read_text()


@st.composite
def config_texts(draw):
    """Config files: random text, random YAML trees, and the real base config truncated, edited or bit-flipped."""
    kind = draw(st.sampled_from(["text", "tree", "truncated", "edited", "flipped", "bad_base", "sections"]))
    if kind == "text":
        return draw(st.text(max_size=200)).encode("utf-8", "surrogatepass")
    if kind == "tree":
        return yaml.safe_dump(draw(JUNK)).encode()
    raw = REAL_CFG_TEXT.encode()
    if kind == "truncated":
        return raw[: draw(st.integers(0, len(raw)))]
    if kind == "edited":
        pos = draw(st.integers(0, len(raw) - 1))
        return raw[:pos] + draw(st.binary(max_size=4)) + raw[pos + draw(st.integers(0, 4)) :]
    if kind == "flipped":
        data = bytearray(raw)
        for _ in range(draw(st.integers(1, 3))):
            data[draw(st.integers(0, len(data) - 1))] ^= 1 << draw(st.integers(0, 7))
        return bytes(data)
    if kind == "bad_base":
        base = draw(st.one_of(JUNK, st.just("nope/missing.yaml"), st.just("SELF")))
        return yaml.safe_dump({"_BASE_CONFIG_": base, "OPTIMIZATION": {"LR": 1.0}}).encode()
    tree = yaml.safe_load(REAL_CFG_TEXT)  # "sections": a launcher-read section or path of the wrong type
    section = draw(st.sampled_from(["DATA_CONFIG", "MODEL", "OPTIMIZATION"]))
    if draw(st.booleans()):
        tree[section] = draw(JUNK)
    else:
        tree["DATA_CONFIG"]["DATA_ROOT"] = draw(JUNK)
        tree["MODEL"]["MOTION_DECODER"]["INTENTION_POINTS_FILE"] = draw(JUNK)
    return yaml.safe_dump(tree).encode()


def _leaf_paths(node, prefix=""):
    for key, value in node.items():
        path = f"{prefix}.{key}" if prefix else str(key)
        yield path
        if isinstance(value, dict):
            yield from _leaf_paths(value, path)


BASE_CFG = load_config(CFG)
CFG_PATHS = sorted(p for p in _leaf_paths(BASE_CFG) if "ROOT_DIR" not in p)
SET_VALUES = st.one_of(
    st.text(max_size=12),
    st.integers().map(str),
    st.floats().map(repr),
    st.just("true"),
    st.just("[1, 2]"),
    st.just("a,b,c"),
    st.just("k:v"),
    st.just("{'a': 1}"),
    st.just("None"),
    st.just("[" * 50),
    st.just("1e400"),
    st.just("'quoted'"),
)


def _lookup(cfg, key):
    for part in key.split("."):
        cfg = cfg[part]
    return cfg


def _typed_text(draw, current) -> str:
    """``--set`` text of a random value of ``current``'s type."""
    if isinstance(current, bool):
        return draw(st.sampled_from(["True", "False", "true", "false"]))
    if isinstance(current, int):
        return str(draw(st.integers(-5, 10**6)))
    if isinstance(current, float):
        return repr(draw(st.floats(-1e3, 1e3)))
    if isinstance(current, (list, tuple)):
        items = draw(st.lists(st.sampled_from(list(current) or [1]), max_size=4))
        return ",".join(map(str, items)) if items else "[]"
    if isinstance(current, dict):
        key = draw(st.sampled_from(sorted(current) or ["x"]))
        return f"{key}:{current.get(key, 1)}"
    return draw(st.text("abcxyz_/.", max_size=12))


@st.composite
def set_lists(draw):
    items = []
    for _ in range(draw(st.sampled_from([1, 1, 2, 3]))):
        kind = draw(st.sampled_from(["typed"] * 4 + ["known", "unknown_leaf", "unknown", "section"]))
        key = draw(st.sampled_from(CFG_PATHS))
        if kind == "typed":  # a value of the type the key holds: the accepted side
            items += [key, _typed_text(draw, _lookup(BASE_CFG, key))]
            continue
        if kind == "unknown_leaf":
            key = f"{key}.{draw(st.text('ABCXYZ_', min_size=1, max_size=6))}"
        elif kind == "unknown":
            key = ".".join(draw(st.lists(st.text("ABCDEFGH_.", min_size=1, max_size=6), min_size=1, max_size=3)))
        elif kind == "section":
            key = key.rsplit(".", 1)[0]
        items += [key, draw(SET_VALUES)]
    if draw(st.integers(0, 5)) == 0:
        items.append("DANGLING")
    return items


KIN_KEYS = [
    "FORMULATION",
    "VARIANCE",
    "DT",
    "WHEELBASE_RULE",
    "WHEELBASE_VALUE",
    "STEER_BOUND",
    "DENSE_HEAD",
    "INITIAL_STATE",
]
KIN_VALUES = st.one_of(
    JUNK,
    st.sampled_from(
        [
            "F1",
            "F2",
            "F3",
            "F4",
            "f3",
            "F5",
            "paper",
            "EKF",
            "uniform",
            "learnable",
            "length",
            "scaled",
            "fixed",
            "Fixed",
        ]
    ),
    st.floats(-2, 5),
    st.sampled_from([0.1, 1.0, 1e9, float("inf"), float("nan"), -0.1]),
)
STATE_VALUES = st.fixed_dictionaries(
    {},
    optional={
        "TRAJS_KEY": st.one_of(st.just("obj_trajs"), JUNK),
        "VELOCITY_CHANNELS": st.one_of(st.just([25, 26]), st.lists(st.integers(-2, 40), max_size=3), JUNK),
        "LENGTH_CHANNEL": st.one_of(st.integers(-2, 40), JUNK),
        "HEADING_CHANNELS": st.one_of(st.just([23, 24]), st.lists(st.integers(-2, 40), max_size=3)),
        # never an importable module of this environment: the fuzz must not import (and run) arbitrary code
        "FUNCTION": st.one_of(st.sampled_from(["nope_mtrk_fuzz.mod:fn", "nope_mtrk_fuzz:", ":fn", "", "a.b.c"]), JUNK),
        "EXTRA": JUNK,
    },
)


#: values today's validation accepts, so that the fuzz also walks the accepted side
KIN_VALID = {
    "FORMULATION": st.sampled_from(["F1", "F2", "F3", "F4", "f4"]),
    "VARIANCE": st.sampled_from(["paper", "independent", "ekf", "uniform", "learnable", "EKF"]),
    "DT": st.floats(0.01, 1.0),
    "WHEELBASE_RULE": st.sampled_from(["length", "scaled", "fixed"]),
    "WHEELBASE_VALUE": st.floats(0.1, 5.0),
    "STEER_BOUND": st.one_of(st.none(), st.floats(0.1, 1.5)),
    "DENSE_HEAD": st.booleans(),
    "INITIAL_STATE": st.one_of(
        st.none(),
        st.fixed_dictionaries(
            {},
            optional={
                "TRAJS_KEY": st.just("obj_trajs"),
                "VELOCITY_CHANNELS": st.just([25, 26]),
                "LENGTH_CHANNEL": st.just(3),
                "HEADING_CHANNELS": st.just([23, 24]),
            },
        ),
    ),
}


@st.composite
def kinematics_blocks(draw):
    if draw(st.integers(0, 9)) == 0:
        return draw(JUNK)
    block = {"FORMULATION": draw(KIN_VALID["FORMULATION"])} if draw(st.booleans()) else {}
    for key in draw(st.lists(st.sampled_from(KIN_KEYS + ["UNKNOWN", "dt"]), max_size=6, unique=True)):
        valid = key in KIN_VALID and draw(st.integers(0, 3)) > 0
        block[key] = draw(KIN_VALID[key] if valid else STATE_VALUES if key == "INITIAL_STATE" else KIN_VALUES)
    return block


# ====================================================================================== configs and --set
def _check_config_file(tmp_path_factory, data: bytes, via_cli: bool) -> None:
    folder = tmp_path_factory.mktemp("cfg")
    path = folder / "fuzzed.yaml"
    text = data.replace(b"SELF", str(path).encode())
    path.write_bytes(text)
    with no_hang():
        try:
            cfg = load_config(path)
        except ConfigError as err:
            assert str(path) in str(err) or "fuzzed.yaml" in str(err), str(err)
            cfg = None
    assert cfg is None or isinstance(cfg, EasyDict)
    record("inputs fuzzed: load_config (config files)", "outcome refused" if cfg is None else "outcome loaded")
    if via_cli:
        from mtr_kinematic.engine.commands.train import train_main

        record("inputs fuzzed: tools/train.py --cfg_file", "")
        rc, _, lines = run_main(
            train_main, ["--cfg_file", str(path), "--output_root", str(folder / "out"), *NO_REAL_DATA]
        )
        assert rc == 2, lines[-5:]
        one_error_line(lines, "tools/train.py", path, "fuzzed.yaml", "DATA_CONFIG", "MODEL", "OPTIMIZATION")


def _check_set(items, tmp_path_factory, via_cli: bool) -> None:
    cfg = copy.deepcopy(BASE_CFG)
    with no_hang():
        try:
            cfg_from_list(items, cfg)
        except ConfigError as err:
            assert str(err).startswith("--set") and ("KEY VALUE" in str(err) or any(k in str(err) for k in items[::2]))
            cfg = None
    if cfg is not None:  # every override kept the type of the value it replaced (ints may fill floats)
        for key in items[0::2]:
            old, new = BASE_CFG, cfg
            for part in key.split("."):
                old, new = old[part], new[part]
            assert type(new) is type(old) or (isinstance(old, (list, tuple)) and isinstance(new, (list, tuple))), (
                key,
                old,
                new,
            )
    record("inputs fuzzed: --set overrides", "outcome refused" if cfg is None else "outcome applied")
    if via_cli:
        from mtr_kinematic.engine.commands.train import train_main

        record("inputs fuzzed: tools/train.py --set", "")
        out = tmp_path_factory.mktemp("set")
        rc, _, lines = run_main(
            train_main, ["--cfg_file", CFG, "--output_root", str(out), "--set", *NO_REAL_DATA[1:], *items]
        )
        assert rc == 2, lines[-5:]  # a bad override, or (accepted) the missing data/waymo of the repository
        one_error_line(lines, "tools/train.py", "--set", "DATA_CONFIG", "MODEL", "OPTIMIZATION", "INTENTION")


# ================================================================================================ KINEMATICS
def _check_kinematics(block) -> None:
    from mtr_kinematic.heads import KinematicsConfig, KinematicsConfigError, parse_kinematics_config

    with no_hang():
        try:
            out = parse_kinematics_config(block)
        except KinematicsConfigError as err:
            assert "MODEL.MOTION_DECODER.KINEMATICS" in str(err), str(err)
            record("inputs fuzzed: KINEMATICS block", "outcome refused")
            return
    assert isinstance(out, KinematicsConfig)
    record("inputs fuzzed: KINEMATICS block", "outcome accepted")


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    return make_workspace(tmp_path_factory.mktemp("ws_fuzz"), num_train=2, num_val=2)


@settings(FAST, max_examples=6)
@given(key=st.sampled_from(sorted(BASE_CFG.MODEL.MOTION_DECODER.KINEMATICS)), value=KIN_VALUES)
def test_kinematics_through_train_py(ws, tmp_path_factory, key, value):
    """A rejected KINEMATICS value given to tools/train.py: exit code 2 and one line naming the key."""
    from mtr_kinematic.engine.commands.train import train_main
    from mtr_kinematic.heads import KinematicsConfigError, parse_kinematics_config

    block = dict(BASE_CFG.MODEL.MOTION_DECODER.KINEMATICS, **{key: value})
    try:
        parse_kinematics_config(block)
        assume(False)  # accepted values would train: only the rejected ones are run through the launcher
    except KinematicsConfigError:
        pass
    record("inputs fuzzed: tools/train.py KINEMATICS", "")
    text = value if isinstance(value, str) else repr(value)
    out = tmp_path_factory.mktemp("kin")
    rc, _, lines = run_main(
        train_main, train_args(ws, out, "k", "--epochs", "1", sets=[f"MODEL.MOTION_DECODER.KINEMATICS.{key}", text])
    )
    assert rc == 2, lines[-5:]
    one_error_line(lines, "tools/train.py", f"KINEMATICS.{key}", "KINEMATICS")


# ============================================================================================ result.pkl
def _base_result(seed: int):
    from mtr_kinematic.testing import synthetic_result

    return synthetic_result(2, objects_per_scene=(1, 3), seed=seed)


def _damaged(draw, data: bytes, kind: str) -> bytes:
    """``data`` cut short (``kind == 'truncated'``), with one bit flipped (``'flipped'``), or as it is."""
    if kind == "truncated":
        return data[: draw(st.integers(0, len(data) - 1))]
    if kind == "flipped":
        buf = bytearray(data)
        buf[draw(st.integers(0, len(buf) - 1))] ^= 1 << draw(st.integers(0, 7))
        return bytes(buf)
    return data


ARRAY_KEYS = ["pred_trajs", "pred_scores", "gt_trajs", "pred_covs"]
ALL_KEYS = ["scenario_id", "object_id", "object_type", "track_index_to_predict", *ARRAY_KEYS]


@st.composite
def result_files(draw):
    """A result.pkl's bytes: a valid synthetic result with mutations, or a malformed file."""
    kind = draw(st.sampled_from(["mutated"] * 6 + ["empty", "top", "truncated", "flipped", "unsafe"]))
    result = _base_result(draw(st.integers(0, 3)))
    if kind == "empty":
        return pickle.dumps(draw(st.sampled_from([[], [[]], [[], []], ()])))
    if kind == "top":
        return pickle.dumps(draw(JUNK))
    if kind == "unsafe":
        return pickle.dumps(EasyDict(a=1))
    for _ in range(draw(st.integers(1, 3))):
        scene = draw(st.integers(0, len(result) - 1))
        if not result[scene]:
            continue
        obj = result[scene][draw(st.integers(0, len(result[scene]) - 1))]
        op = draw(
            st.sampled_from(
                ["drop", "junk", "nonfinite", "shape", "scores", "dup_object", "dup_scene", "empty_scene", "dtype"]
            )
        )
        key = draw(st.sampled_from(ALL_KEYS))
        numeric = isinstance(obj.get(key), np.ndarray) and obj[key].dtype.kind in "fiub" and obj[key].ndim > 0
        if op in ("nonfinite", "shape", "dtype") and not numeric:  # an earlier mutation replaced the array
            op = "drop"
        if op == "drop":
            obj.pop(key, None)
        elif op == "junk":
            obj[key] = draw(JUNK)
        elif op == "nonfinite" and obj[key].size:
            arr = np.array(obj[key], dtype=np.float64 if key == "gt_trajs" else np.float32)
            arr.reshape(-1)[draw(st.integers(0, arr.size - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
            obj[key] = arr
        elif op == "shape":
            arr = obj[key]
            obj[key] = draw(st.sampled_from([arr[..., :1], arr[None], arr.reshape(-1), arr[:0], arr.T]))
        elif op == "scores":
            obj["pred_scores"] = np.asarray(
                draw(st.sampled_from([[0.0] * 6, [-1.0] * 6, [1.0] * 5, [1.0] * 7])), np.float32
            )
        elif op == "dup_object":
            result[scene].append(copy.deepcopy(obj))
        elif op == "dup_scene":
            result.append(copy.deepcopy(result[scene]))
        elif op == "empty_scene":
            result[scene] = []
        elif op == "dtype":
            obj[key] = np.asarray(obj[key]).astype(draw(st.sampled_from([object, str, np.int8, bool])))
    data = pickle.dumps(result)
    return _damaged(draw, data, kind)


def _check_evaluate(tmp_path_factory, data: bytes) -> None:
    folder = tmp_path_factory.mktemp("res")
    path, out = folder / "result.pkl", folder / "eval_metrics.json"
    path.write_bytes(data)
    rc, _, lines = run_main(evaluate_tool.main, [str(path), "--out", str(out)])
    record("inputs fuzzed: tools/evaluate.py result.pkl", f"outcome exit {rc}")
    if rc == 0:
        assert json.loads(out.read_text())["schema"] == "mtr_kinematic.eval/1"
    else:
        assert rc == 2, lines[-5:]
        one_error_line(lines, "tools/evaluate.py", path)
        assert not out.exists(), "a refused input wrote its JSON"
    assert [p.name for p in folder.iterdir()] in (
        ["result.pkl"],
        ["result.pkl", "eval_metrics.json"],
        ["eval_metrics.json", "result.pkl"],
    ), list(folder.iterdir())


def _check_submission(tmp_path_factory, meta, data: bytes) -> None:
    from mtr_kinematic.evaluation.submission import read_submission

    folder = tmp_path_factory.mktemp("sub")
    path, out = folder / "result.pkl", folder / "sub" / "submission.tar.gz"
    path.write_bytes(data)
    rc, _, lines = run_main(submission_tool.main, [str(path), "--meta", str(meta), "--out", str(out)])
    record("inputs fuzzed: tools/make_submission.py result.pkl", f"outcome exit {rc}")
    if rc == 0:
        assert read_submission(out), "an empty submission"
    else:
        assert rc == 2, lines[-5:]
        one_error_line(lines, "tools/make_submission.py", path)
        assert not out.exists()
    assert not out.parent.exists() or [p.name for p in out.parent.iterdir()] in ([], ["submission.tar.gz"])


def test_named_malformed_results_end_in_clear_lines(tmp_path, meta):
    """The cases the issue names, one by one: missing keys, wrong shapes, NaN / inf, an empty split, duplicates."""
    base = _base_result(0)
    obj0 = base[0][0]
    cases = {
        "missing key": ([[{k: v for k, v in obj0.items() if k != "pred_scores"}]], "lacks key(s) ['pred_scores']"),
        "wrong shape": ([[dict(obj0, pred_trajs=obj0["pred_trajs"][:, :40])]], "pred_trajs must be (K, 80, 2)"),
        "NaN trajectory": ([[dict(obj0, pred_trajs=np.full_like(obj0["pred_trajs"], np.nan))]], "non-finite"),
        "inf score": ([[dict(obj0, pred_scores=np.full_like(obj0["pred_scores"], np.inf))]], "pred_scores"),
        "empty split": ([], "holds no prediction dicts"),
        "duplicated object": ([[obj0], [copy.deepcopy(obj0)]], f"object {obj0['object_id']} is predicted 2 times"),
    }
    for name, (result, fragment) in cases.items():
        path = tmp_path / f"{name.replace(' ', '_')}.pkl"
        path.write_bytes(pickle.dumps(result))
        rc, _, lines = run_main(evaluate_tool.main, [str(path), "--out", str(tmp_path / "x.json")])
        assert rc == 2 and len(lines) == 1, (name, lines)
        assert str(path) in lines[0] and fragment in lines[0], (name, lines[0])
        record("inputs fuzzed: tools/evaluate.py result.pkl", name)
    # the submission writer keeps an object's first copy (documented) but refuses non-finite values
    dup = tmp_path / "dup_sub.pkl"
    dup.write_bytes(pickle.dumps([[obj0], [copy.deepcopy(obj0)]]))
    rc, _, lines = run_main(submission_tool.main, [str(dup), "--meta", str(meta), "--out", str(tmp_path / "s.tar.gz")])
    assert rc == 0, lines
    nan = tmp_path / "nan_sub.pkl"
    nan.write_bytes(pickle.dumps([[dict(obj0, pred_trajs=np.full_like(obj0["pred_trajs"], np.nan))]]))
    rc, _, lines = run_main(submission_tool.main, [str(nan), "--meta", str(meta), "--out", str(tmp_path / "n.tar.gz")])
    assert rc == 2 and "pred_trajs has NaN or inf" in lines[-1] and not (tmp_path / "n.tar.gz").exists(), lines


# ====================================================================================== preprocessed files
@pytest.fixture(scope="module")
def dataset_env(ws, tmp_path_factory):
    """A copy of the workspace's training split whose first scene each example overwrites, and its dataset."""
    from mtr_kinematic.data.dataset import WaymoDataset
    from mtr_kinematic.utils.safe_pickle import load_file

    root = tmp_path_factory.mktemp("ds_fuzz")
    shutil.copytree(ws.data_root, root / "processed")
    infos_path = root / "processed" / "processed_scenarios_training_infos.pkl"
    infos = load_file(infos_path)
    cfg = copy.deepcopy(BASE_CFG.DATA_CONFIG)
    cfg.DATA_ROOT = str(root / "processed")
    dataset = WaymoDataset(cfg, training=True)
    scene_path = dataset.scene_path(0)  # the scene of item 0 after the info filters
    return {
        "dataset": dataset,
        "scene_path": scene_path,
        "scene": load_file(scene_path),
        "cfg": cfg,
        "infos": infos,
        "infos_path": infos_path,
    }


def _mutate_tree(draw, tree):
    """One mutation at a random place of a nested dict: drop, replace by junk, NaN / inf, reshape, bad index."""
    paths = []

    def walk(node, path):
        if isinstance(node, dict):
            for key, value in node.items():
                paths.append(path + (key,))
                walk(value, path + (key,))

    walk(tree, ())
    path = draw(st.sampled_from(paths))
    parent = tree
    for key in path[:-1]:
        parent = parent[key]
    leaf = path[-1]
    value = parent[leaf]
    op = draw(st.sampled_from(["drop", "junk", "nonfinite", "reshape", "index", "empty"]))
    if op == "drop":
        del parent[leaf]
    elif op == "junk":
        parent[leaf] = draw(JUNK)
    elif op == "nonfinite" and isinstance(value, np.ndarray) and value.size and value.dtype.kind == "f":
        value = value.copy()
        value.reshape(-1)[draw(st.integers(0, value.size - 1))] = draw(st.sampled_from([np.nan, np.inf]))
        parent[leaf] = value
    elif op == "reshape" and isinstance(value, np.ndarray) and value.ndim:
        parent[leaf] = draw(st.sampled_from([value[..., :1], value[None], value.reshape(-1), value[:0]]))
    elif op == "index":
        parent[leaf] = draw(st.sampled_from([-1, 10**6, [10**6], [-3], 2.5, "0"]))
    elif op == "empty":
        parent[leaf] = type(value)() if isinstance(value, (list, dict, str)) else value
    return tree


@st.composite
def scene_files(draw, scene):
    kind = draw(st.sampled_from(["mutated"] * 6 + ["truncated", "flipped", "unsafe", "junk"]))
    if kind == "unsafe":
        return pickle.dumps(EasyDict(scene))
    if kind == "junk":
        return pickle.dumps(draw(JUNK))
    tree = copy.deepcopy(scene)
    for _ in range(draw(st.integers(1, 2))):
        tree = _mutate_tree(draw, tree)
    data = pickle.dumps(tree)
    return _damaged(draw, data, kind)


def _check_scene(env, data: bytes) -> None:
    from mtr_kinematic.data.file_check import DataFileError
    from mtr_kinematic.utils.safe_pickle import PickleLoadError

    env["scene_path"].write_bytes(data)
    with no_hang():
        try:
            sample = env["dataset"][0]
        except (DataFileError, PickleLoadError) as err:
            assert str(env["scene_path"]) in str(err), str(err)
            assert "\n" not in str(err).strip()
            record("inputs fuzzed: dataset scene pickle", "outcome refused")
            return
    record("inputs fuzzed: dataset scene pickle", "outcome read")
    assert {"obj_trajs", "center_gt_trajs", "map_polylines"} <= set(sample)
    assert all(np.isfinite(v).all() for v in sample.values() if isinstance(v, np.ndarray) and v.dtype.kind == "f")


@st.composite
def info_files(draw, infos):
    kind = draw(st.sampled_from(["mutated"] * 4 + ["truncated", "junk", "unsafe"]))
    if kind == "junk":
        return pickle.dumps(draw(JUNK))
    if kind == "unsafe":
        return pickle.dumps([EasyDict(i) for i in infos])
    tree = copy.deepcopy(infos)
    entry = draw(st.integers(0, len(tree) - 1))
    tree[entry] = _mutate_tree(draw, {"x": tree[entry]}).get("x", None)  # the entry itself may be dropped
    return _damaged(draw, pickle.dumps(tree), kind)


def _check_infos(env, data: bytes) -> None:
    from mtr_kinematic.data.dataset import WaymoDataset
    from mtr_kinematic.data.file_check import DataFileError
    from mtr_kinematic.utils.safe_pickle import PickleLoadError

    original = env["infos_path"].read_bytes()
    env["infos_path"].write_bytes(data)
    try:
        with no_hang():
            try:
                ds = WaymoDataset(env["cfg"], training=True)
            except (DataFileError, PickleLoadError) as err:
                assert str(env["infos_path"]) in str(err), str(err)
                record("inputs fuzzed: dataset info file", "outcome refused")
                return
            record("inputs fuzzed: dataset info file", "outcome read")
            for i in range(len(ds)):  # what the infos name must exist and load, or say which file is missing
                try:
                    ds[i]
                except (DataFileError, PickleLoadError, FileNotFoundError) as err:
                    assert "sample_" in str(err) or str(env["infos_path"]) in str(err), str(err)
    finally:
        env["infos_path"].write_bytes(original)


@pytest.mark.parametrize("workers", ["0", "1"])
def test_training_on_a_corrupt_scene_is_one_line(ws, tmp_path, workers):
    """Through tools/train.py (and a data-loader worker, which re-raises the dataset's error): exit 2, one line."""
    from mtr_kinematic.engine.commands.train import train_main

    data = tmp_path / "processed"
    shutil.copytree(ws.data_root, data)
    victim = sorted((data / "processed_scenarios_training").glob("sample_*.pkl"))[0]
    scene = pickle.loads(victim.read_bytes())
    scene["track_infos"]["trajs"] = scene["track_infos"]["trajs"][:, :5]  # fewer steps than the current one
    victim.write_bytes(pickle.dumps(scene))
    args = train_args(
        ws,
        tmp_path,
        "c",
        "--batch_size",
        "2",
        "--epochs",
        "1",
        "--not_eval_with_train",
        sets=["DATA_CONFIG.DATA_ROOT", str(data)],
    )
    args[args.index("--workers") + 1] = workers
    rc, _, lines = run_main(train_main, args)
    assert rc == 2, lines[-5:]
    last = one_error_line(lines, "tools/train.py", victim)
    assert "current_time_index" in last, last
    record("inputs fuzzed: tools/train.py corrupt scene", workers)


# ================================================================================================ TFRecords
@pytest.fixture(scope="module")
def tfrecord(tmp_path_factory):
    pytest.importorskip("waymo_open_dataset.protos.scenario_pb2")
    from mtr_kinematic.synthetic import write_synthetic_shards

    (path,) = write_synthetic_shards(tmp_path_factory.mktemp("tfr") / "training", 3, preset="simple")
    return path.read_bytes()


@st.composite
def damaged_records(draw, data: bytes):
    buf = bytearray(data)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["truncate", "flip", "flip", "insert", "zero"]))
        if not buf:
            break
        pos = draw(st.integers(0, len(buf) - 1))
        if op == "truncate":
            del buf[pos:]
        elif op == "flip":
            buf[pos] ^= 1 << draw(st.integers(0, 7))
        elif op == "insert":
            buf[pos:pos] = draw(st.binary(min_size=1, max_size=16))
        else:
            buf[pos : pos + draw(st.integers(1, 64))] = bytes(min(64, len(buf) - pos))
    return bytes(buf)


def _check_preprocess(tmp_path_factory, data: bytes) -> None:
    from mtr_kinematic.data.file_check import check_infos, check_scene
    from mtr_kinematic.utils.safe_pickle import load_file

    folder = tmp_path_factory.mktemp("pre")
    raw = folder / "raw" / "training"
    raw.mkdir(parents=True)
    (raw / "training.tfrecord-00000-of-00001").write_bytes(data)
    out = folder / "out"
    rc, stdout, lines = run_main(preprocess_tool.main, [str(raw.parent), str(out), "--workers", "1", "--no-progress"])
    record("inputs fuzzed: tools/preprocess_waymo.py TFRecord", f"outcome exit {rc}")
    assert rc in (0, 1), (rc, lines[-5:])  # 1: the documented partial success (bad records listed, rerun to retry)
    if rc == 1:
        assert lines[-1].startswith("FAILED: ") and "ERROR" in stdout and "training.tfrecord" in stdout, stdout[-2000:]
    infos = load_file(out / "processed_scenarios_training_infos.pkl")
    check_infos(infos, "infos")
    samples = sorted((out / "processed_scenarios_training").glob("sample_*.pkl"))
    assert sorted(f"sample_{i['scenario_id']}.pkl" for i in infos) == [p.name for p in samples]
    for path in samples:  # every written sample is whole and readable
        check_scene(load_file(path), str(path))
    leftovers = [p for p in out.rglob("*") if p.suffix in (".tmp", ".part")]  # atomic writes' temporaries
    assert not leftovers, leftovers


# ====================================================================================== the fuzz tests
#: inputs per entry point: (default suite, ``-m slow``)
EXAMPLES = {
    "config files": (60, 1500),
    "--set": (80, 2000),
    "KINEMATICS": (300, 5000),
    "evaluate.py": (40, 800),
    "make_submission.py": (40, 800),
    "scene pickles": (80, 3000),
    "info files": (50, 1500),
    "TFRecords": (40, 1000),
}


def _entry_point(name: str, request):
    """``(strategy, check)`` of an entry point; the fixtures it needs come from ``request``."""
    factory = request.getfixturevalue("tmp_path_factory")
    if name == "config files":
        return config_texts(), lambda data: _check_config_file(factory, data, via_cli=True)
    if name == "--set":
        return set_lists(), lambda items: _check_set(items, factory, via_cli=True)
    if name == "KINEMATICS":
        return kinematics_blocks(), _check_kinematics
    if name == "evaluate.py":
        return result_files(), lambda data: _check_evaluate(factory, data)
    if name == "make_submission.py":
        meta = request.getfixturevalue("meta")
        return result_files(), lambda data: _check_submission(factory, meta, data)
    if name in ("scene pickles", "info files"):
        env = request.getfixturevalue("dataset_env")
        if name == "scene pickles":
            return scene_files(env["scene"]), lambda data: _check_scene(env, data)
        return info_files(env["infos"]), lambda data: _check_infos(env, data)
    return damaged_records(request.getfixturevalue("tfrecord")), lambda data: _check_preprocess(factory, data)


def _fuzz(name: str, request, slow: bool) -> None:
    strategy, check = _entry_point(name, request)

    @settings(FAST, max_examples=EXAMPLES[name][slow])
    @given(strategy)
    def run(value):
        check(value)

    run()


@pytest.mark.parametrize("name", list(EXAMPLES))
def test_entry_point(name, request):
    _fuzz(name, request, slow=False)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(EXAMPLES))
def test_entry_point_many(name, request):
    _fuzz(name, request, slow=True)
