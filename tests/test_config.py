"""mtr_kinematic.config: _BASE_CONFIG_ rules, --set semantics, paths, validation, upstream yaml."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import pytest
import yaml
from easydict import EasyDict

import mtr_kinematic
from mtr_kinematic import config as C

UPSTREAM_LIKE = """\
DATA_CONFIG:
    DATASET: WaymoDataset
    OBJECT_TYPE: &object_type ['TYPE_VEHICLE', 'TYPE_PEDESTRIAN', 'TYPE_CYCLIST']
    DATA_ROOT: 'data/waymo'
    SPLIT_DIR: {
        'train': 'processed_scenarios_training',
        'test': 'processed_scenarios_validation'
    }
    SAMPLE_INTERVAL: {
        'train': 1,
        'test': 1
    }
    INFO_FILTER_DICT:
        filter_info_by_object_type: *object_type
    NUM_OF_SRC_POLYLINES: 768
    CENTER_OFFSET_OF_MAP: &center_offset [30.0, 0]

MODEL:
    CONTEXT_ENCODER:
        NAME: MTREncoder
        D_MODEL: 256
        USE_LOCAL_ATTN: True
        DROPOUT_OF_ATTN: 0.1
    MOTION_DECODER:
        NAME: MTRDecoder
        OBJECT_TYPE: *object_type
        CENTER_OFFSET_OF_MAP: *center_offset
        INTENTION_POINTS_FILE: data/waymo/cluster_64_center_dict.pkl
        D_MODEL: 512
        LOSS_WEIGHTS: {
            'cls': 1.0,
            'reg': 1.0,
            'vel': 0.5
        }

OPTIMIZATION:
    NUM_EPOCHS: 30
    OPTIMIZER: AdamW
    LR: 0.0001
    DECAY_STEP_LIST: [22, 24, 26, 28]
    GRAD_NORM_CLIP: 1000.0
"""


def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_root_dir_is_repository_root():
    assert C.ROOT_DIR == Path(mtr_kinematic.__file__).resolve().parents[1]
    assert (C.ROOT_DIR / "mtr_kinematic" / "config.py").is_file()


def test_upstream_structure_loads_like_yaml(tmp_path, monkeypatch):
    f = _write(tmp_path / "cfgs" / "waymo" / "mtr+100_percent_data.yaml", UPSTREAM_LIKE)
    monkeypatch.chdir(tmp_path / "cfgs")  # any working directory
    cfg = C.load_config(f)
    raw = yaml.load(UPSTREAM_LIKE, Loader=yaml.FullLoader)
    assert isinstance(cfg, EasyDict) and isinstance(cfg.MODEL.MOTION_DECODER, EasyDict)
    for section in ("DATA_CONFIG", "MODEL", "OPTIMIZATION"):
        assert cfg[section] == raw[section]
    assert cfg.ROOT_DIR == C.ROOT_DIR and cfg.LOCAL_RANK == 0
    assert cfg.MODEL.MOTION_DECODER.OBJECT_TYPE == ["TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST"]
    assert cfg.DATA_CONFIG.INFO_FILTER_DICT.filter_info_by_object_type == cfg.DATA_CONFIG.OBJECT_TYPE
    assert cfg.MODEL.MOTION_DECODER.LOSS_WEIGHTS.vel == 0.5


@pytest.mark.upstream
def test_upstream_100pct_yaml_loads_as_upstream_does(mtr_root, monkeypatch, tmp_path):
    import importlib.util

    path = mtr_root / "tools" / "cfgs" / "waymo" / "mtr+100_percent_data.yaml"
    monkeypatch.chdir(tmp_path)
    cfg = C.load_config(path)
    spec = importlib.util.spec_from_file_location("_upstream_mtr_config", mtr_root / "mtr" / "config.py")
    upstream = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(upstream)
    ref = upstream.cfg_from_yaml_file(str(path), EasyDict())
    assert {k: v for k, v in cfg.items() if k not in ("ROOT_DIR", "LOCAL_RANK")} == ref
    assert cfg.MODEL.CONTEXT_ENCODER.D_MODEL == 256 and cfg.MODEL.MOTION_DECODER.MAP_D_MODEL == 256


@pytest.mark.upstream
def test_upstream_100pct_yaml_builds_the_portable_model(
    mtr_root, upstream_intention_points_path, monkeypatch, tmp_path
):
    from mtr_kinematic.backbone import MotionTransformer

    monkeypatch.chdir(tmp_path)
    cfg = C.load_config(mtr_root / "tools" / "cfgs" / "waymo" / "mtr+100_percent_data.yaml")
    cfg.MODEL.MOTION_DECODER.INTENTION_POINTS_FILE = str(upstream_intention_points_path)
    model = MotionTransformer(cfg.MODEL)
    assert sum(p.numel() for p in model.parameters()) == 65_781_334


def test_bases_relative_nested_and_leaf_override(tmp_path, monkeypatch):
    _write(tmp_path / "cfgs" / "_base_" / "root.yaml", "A: {x: 1, y: 2}\nB: [1, 2]\nC: keep\n")
    _write(tmp_path / "cfgs" / "_base_" / "mid.yaml", "_BASE_CONFIG_: root.yaml\nA: {y: 20, z: 30}\n")
    child = _write(
        tmp_path / "cfgs" / "exp" / "child.yaml",
        "_BASE_CONFIG_: ../_base_/mid.yaml\nA: {x: 100}\nB: [9]\n"
        "MODEL:\n  _BASE_CONFIG_: ../_base_/model.yaml\n  D: 7\n",
    )
    _write(tmp_path / "cfgs" / "_base_" / "model.yaml", "D: 1\nE: 2\n")
    monkeypatch.chdir(tmp_path / "cfgs" / "_base_")  # a cwd where the child's relative base does not exist
    cfg = C.load_config(child)
    assert cfg.A == {"x": 100, "y": 20, "z": 30}
    assert cfg.B == [9] and cfg.C == "keep"
    assert cfg.MODEL.D == 7 and cfg.MODEL.E == 2
    assert cfg._BASE_CONFIG_ == "../_base_/mid.yaml"  # kept as given, like upstream


def test_base_relative_to_cwd_upstream_rule(tmp_path, monkeypatch):
    _write(tmp_path / "run" / "cfgs" / "base.yaml", "A: 1\nB: 2\n")
    child = _write(tmp_path / "elsewhere" / "child.yaml", "_BASE_CONFIG_: cfgs/base.yaml\nB: 3\n")
    monkeypatch.chdir(tmp_path / "run")
    cfg = C.load_config(child)
    assert (cfg.A, cfg.B) == (1, 3)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(C.ConfigError, match="cfgs/base.yaml.*not found"):
        C.load_config(child)


def test_repository_configs_load_from_any_cwd(tmp_path, monkeypatch):
    configs = sorted((C.ROOT_DIR / "cfgs").rglob("*.yaml"))
    if not configs:
        pytest.skip("no configs under cfgs/ yet")
    monkeypatch.chdir(tmp_path)
    for path in configs:
        cfg = C.load_config(path)
        assert isinstance(cfg, EasyDict) and cfg.ROOT_DIR == C.ROOT_DIR, path
    rel = configs[0].relative_to(C.ROOT_DIR)
    assert C.load_config(rel) == C.load_config(configs[0])  # relative to ROOT_DIR from a foreign cwd


def test_cycle_and_bad_files(tmp_path):
    a = _write(tmp_path / "a.yaml", "_BASE_CONFIG_: b.yaml\nX: 1\n")
    _write(tmp_path / "b.yaml", "_BASE_CONFIG_: a.yaml\nY: 1\n")
    with pytest.raises(C.ConfigError, match="cycle"):
        C.load_config(a)
    with pytest.raises(C.ConfigError, match="does not exist"):
        C.load_config(tmp_path / "missing.yaml")
    bad = _write(tmp_path / "bad.yaml", "A: [1, 2\n")
    with pytest.raises(C.ConfigError, match="not valid YAML"):
        C.load_config(bad)
    lst = _write(tmp_path / "list.yaml", "- 1\n- 2\n")
    with pytest.raises(C.ConfigError, match="top level must be a mapping"):
        C.load_config(lst)


@pytest.fixture
def cfg(tmp_path):
    return C.load_config(_write(tmp_path / "x.yaml", UPSTREAM_LIKE))


def test_set_scalars_and_types(cfg):
    C.cfg_from_list(
        [
            "MODEL.MOTION_DECODER.D_MODEL",
            "128",
            "OPTIMIZATION.LR",
            "1e-3",
            "MODEL.CONTEXT_ENCODER.USE_LOCAL_ATTN",
            "False",
            "MODEL.MOTION_DECODER.NAME",
            "MyHead",
            "OPTIMIZATION.GRAD_NORM_CLIP",
            "10",
        ],
        cfg,
    )
    assert cfg.MODEL.MOTION_DECODER.D_MODEL == 128 and type(cfg.MODEL.MOTION_DECODER.D_MODEL) is int
    assert cfg.OPTIMIZATION.LR == 1e-3
    assert cfg.MODEL.CONTEXT_ENCODER.USE_LOCAL_ATTN is False
    assert cfg.MODEL.MOTION_DECODER.NAME == "MyHead"
    assert cfg.OPTIMIZATION.GRAD_NORM_CLIP == 10.0 and type(cfg.OPTIMIZATION.GRAD_NORM_CLIP) is float
    C.cfg_from_list(["DATA_CONFIG.DATA_ROOT", "123"], cfg)  # digits replacing a string stay text
    assert cfg.DATA_CONFIG.DATA_ROOT == "123"
    with pytest.raises(C.ConfigError, match=r"MODEL\.MOTION_DECODER\.D_MODEL.*1\.5.*int"):
        C.cfg_from_list(["MODEL.MOTION_DECODER.D_MODEL", "1.5"], cfg)
    with pytest.raises(C.ConfigError, match="bool"):
        C.cfg_from_list(["MODEL.CONTEXT_ENCODER.USE_LOCAL_ATTN", "3"], cfg)


def test_set_lists_and_sections(cfg):
    C.cfg_from_list(["OPTIMIZATION.DECAY_STEP_LIST", "5,10", "DATA_CONFIG.CENTER_OFFSET_OF_MAP", "[10, 2]"], cfg)
    assert cfg.OPTIMIZATION.DECAY_STEP_LIST == [5, 10]
    assert cfg.DATA_CONFIG.CENTER_OFFSET_OF_MAP == [10.0, 2.0]
    assert all(type(v) is float for v in cfg.DATA_CONFIG.CENTER_OFFSET_OF_MAP)
    C.cfg_from_list(["MODEL.MOTION_DECODER.OBJECT_TYPE", "TYPE_VEHICLE"], cfg)
    assert cfg.MODEL.MOTION_DECODER.OBJECT_TYPE == ["TYPE_VEHICLE"]
    C.cfg_from_list(["MODEL.MOTION_DECODER.LOSS_WEIGHTS", "vel:0.2,cls:2"], cfg)
    assert cfg.MODEL.MOTION_DECODER.LOSS_WEIGHTS == {"cls": 2.0, "reg": 1.0, "vel": 0.2}
    C.cfg_from_list(["DATA_CONFIG.SAMPLE_INTERVAL", "{'train': 100}"], cfg)
    assert cfg.DATA_CONFIG.SAMPLE_INTERVAL == {"train": 100, "test": 1}
    with pytest.raises(C.ConfigError, match=r"no key 'foo'.*allowed keys.*'cls'"):
        C.cfg_from_list(["MODEL.MOTION_DECODER.LOSS_WEIGHTS", "foo:1"], cfg)
    with pytest.raises(C.ConfigError, match="int"):
        C.cfg_from_list(["OPTIMIZATION.DECAY_STEP_LIST", "5,1.5"], cfg)


def test_set_errors_name_key_and_allowed(cfg):
    with pytest.raises(
        C.ConfigError,
        match=r"no key 'DECODER' under MODEL; allowed keys there: \['CONTEXT_ENCODER', 'MOTION_DECODER'\]",
    ):
        C.cfg_from_list(["MODEL.DECODER.D_MODEL", "1"], cfg)
    with pytest.raises(C.ConfigError, match="odd number"):
        C.cfg_from_list(["MODEL.MOTION_DECODER.D_MODEL"], cfg)
    with pytest.raises(C.ConfigError, match="<top level>"):
        C.cfg_from_list(["NOPE", "1"], cfg)


def test_load_config_with_set(tmp_path):
    cfg = C.load_config(_write(tmp_path / "x.yaml", UPSTREAM_LIKE), set_cfgs=["OPTIMIZATION.NUM_EPOCHS", "2"])
    assert cfg.OPTIMIZATION.NUM_EPOCHS == 2


def test_merge_new_config_upstream_rule():
    cfg = EasyDict({"A": {"x": 1, "y": 2}, "B": 1})
    C.merge_new_config(cfg, {"A": {"y": 3, "z": {"w": 4}}, "B": [1], "C": "c"})
    assert cfg == {"A": {"x": 1, "y": 3, "z": {"w": 4}}, "B": [1], "C": "c"}
    assert isinstance(cfg.A.z, EasyDict)


def test_resolve_path(tmp_path):
    assert C.resolve_path("data/waymo/x.pkl") == C.ROOT_DIR / "data" / "waymo" / "x.pkl"
    assert C.resolve_path(tmp_path / "abs.pkl") == tmp_path / "abs.pkl"
    assert C.resolve_path("a.pkl", root=tmp_path) == tmp_path / "a.pkl"
    assert C.resolve_path("~/a.pkl") == Path(os.path.expanduser("~")) / "a.pkl"


def test_validation_helpers_name_file_and_key(cfg, tmp_path):
    dec = cfg.MODEL.MOTION_DECODER
    file, prefix = C.config_origin(dec)
    assert file == (tmp_path / "x.yaml").resolve() and prefix == "MODEL.MOTION_DECODER"
    assert C.require(dec, "D_MODEL", int) == 512
    with pytest.raises(
        C.ConfigError, match=rf"{tmp_path.name}/x.yaml: MODEL\.MOTION_DECODER\.NUM_MOTION_MODES is required"
    ):
        C.require(dec, "NUM_MOTION_MODES")
    with pytest.raises(C.ConfigError, match=r"MODEL\.MOTION_DECODER\.NAME = 'MTRDecoder': must be int"):
        C.check_type(dec, "NAME", int)
    with pytest.raises(C.ConfigError, match=r"MODEL\.CONTEXT_ENCODER\.USE_LOCAL_ATTN = True: must be int"):
        C.check_type(cfg.MODEL.CONTEXT_ENCODER, "USE_LOCAL_ATTN", int)  # bools are not numbers
    assert C.check_choice(cfg.OPTIMIZATION, "OPTIMIZER", ["Adam", "AdamW"]) == "AdamW"
    with pytest.raises(C.ConfigError, match=r"OPTIMIZATION\.OPTIMIZER = 'AdamW': allowed values are \['SGD'\]"):
        C.check_choice(cfg.OPTIMIZATION, "OPTIMIZER", ["SGD"])
    assert C.check_choice(cfg.OPTIMIZATION, "SCHEDULER", ["cosine"], default="cosine") == "cosine"
    assert C.key_description({"a": 1}, "a") == "config key a"


def test_log_and_dump(cfg, caplog, tmp_path):
    logger = logging.getLogger("test_config_log")
    with caplog.at_level(logging.INFO, logger="test_config_log"):
        C.log_config_to_file(cfg, logger=logger)
    text = caplog.text
    assert "cfg.MODEL.MOTION_DECODER.D_MODEL: 512" in text and "cfg.MODEL = edict()" in text
    dumped = yaml.safe_load(C.config_to_yaml(cfg))
    assert dumped["ROOT_DIR"] == str(C.ROOT_DIR) and dumped["MODEL"] == cfg.MODEL
    assert C.experiment_group_and_tag(C.ROOT_DIR / "cfgs" / "waymo" / "mtr_f1_1pct.yaml") == ("waymo", "mtr_f1_1pct")
    assert C.experiment_group_and_tag(tmp_path / "grp" / "t.yaml") == ("grp", "t")
