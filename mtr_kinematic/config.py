"""MTR-style YAML configs: ``_BASE_CONFIG_`` inheritance, ``--set`` overrides, path resolution, validation.

A config is a YAML mapping turned into an :class:`easydict.EasyDict`, with the sections upstream MTR uses
(``DATA_CONFIG``, ``MODEL.CONTEXT_ENCODER``, ``MODEL.MOTION_DECODER``, ``OPTIMIZATION``). Compared with
upstream's ``mtr/config.py`` the rules here are a superset:

- ``_BASE_CONFIG_: <path>`` in any mapping (top level or nested) loads that file first and merges the
  mapping's own keys over it recursively (leaves of the including file win, sections are merged, the key
  ``_BASE_CONFIG_`` itself stays as given, like upstream). A relative base path is looked up, in order,
  next to the including file, in the current working directory (upstream's rule) and under
  :data:`ROOT_DIR`; the first existing file is used. Bases may have bases of their own (upstream does not
  follow those); a cycle raises :class:`ConfigError`.
- :func:`cfg_from_list` implements ``--set KEY VALUE ...`` (dotted key paths that must exist, values
  through ``ast.literal_eval``, type checks against the current value, ``a,b,c`` for lists and
  ``k:v,k2:v2`` for sections) with clear errors instead of assertions. The keys of the sections in
  :data:`SECTION_DEFAULTS` (``DATA_CONFIG.INPUT_NOISE``, the scalar keys of ``KINEMATICS``) may be set on
  a config that leaves them out.
- :data:`ROOT_DIR` is the repository root of this package; ``load_config`` stores it as ``cfg.ROOT_DIR``
  (with ``cfg.LOCAL_RANK = 0``), and :func:`resolve_path` joins relative data/intention-point paths to it,
  so every config works from any working directory.

Every loaded section remembers its file and key path, so :func:`require`, :func:`check_choice` and
:func:`check_type` can name both in their errors.
"""

from __future__ import annotations

import ast
import logging
import os
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import yaml
from easydict import EasyDict

__all__ = [
    "ROOT_DIR",
    "BASE_KEY",
    "ConfigError",
    "load_config",
    "cfg_from_yaml_file",
    "cfg_from_list",
    "merge_new_config",
    "resolve_path",
    "config_origin",
    "key_description",
    "require",
    "check_choice",
    "check_type",
    "log_config_to_file",
    "config_to_yaml",
    "experiment_group_and_tag",
]

#: Repository root of this package (the folder that holds ``mtr_kinematic/`` and ``cfgs/``).
ROOT_DIR: Path = Path(__file__).resolve().parents[1]

#: The inheritance key, as upstream spells it.
BASE_KEY = "_BASE_CONFIG_"

_ORIGIN_ATTR = "_mtrk_origin"  # (file or None, key path) stored outside the dict items

#: Sections whose every key ``--set`` accepts even where a config leaves the key (or the section) out:
#: dotted path -> ``"module:function"`` returning the section's defaults (imported on first use).
SECTION_DEFAULTS: dict[str, str] = {
    "DATA_CONFIG.INPUT_NOISE": "mtr_kinematic.data.noise:default_section",
    "MODEL.MOTION_DECODER.KINEMATICS": "mtr_kinematic.heads.config:default_section",
}


class ConfigError(ValueError):
    """A config file or override is invalid; the message names the file, the key path and what to do."""


# ---------------------------------------------------------------------------------------------- paths
def resolve_path(path: str | os.PathLike, root: str | os.PathLike | None = None) -> Path:
    """Resolve a config path: ``~`` is expanded, absolute paths are kept, relative ones join ``root``.

    Args:
        path: a path from a config (``DATA_ROOT``, ``INTENTION_POINTS_FILE``, ...).
        root: the base for relative paths (default :data:`ROOT_DIR`; pass ``cfg.ROOT_DIR`` to honour a
            config whose ``ROOT_DIR`` was changed).
    """
    p = Path(os.fspath(path)).expanduser()
    if p.is_absolute():
        return p
    return Path(root if root is not None else ROOT_DIR) / p


def _find_base(base: str, including_file: Path | None) -> Path:
    """Locate a ``_BASE_CONFIG_`` file (see the module docstring for the search order)."""
    p = Path(os.fspath(base)).expanduser()
    if p.is_absolute():
        candidates = [p]
    else:
        candidates = []
        if including_file is not None:
            candidates.append(including_file.parent / p)
        for c in (Path.cwd() / p, ROOT_DIR / p):
            if c not in candidates:
                candidates.append(c)
    for c in candidates:
        if c.is_file():
            return c.resolve()
    where = f"{including_file}" if including_file is not None else "<mapping>"
    raise ConfigError(
        f"{where}: {BASE_KEY}: {base!r} not found; looked in "
        + ", ".join(str(c) for c in candidates)
        + ". Give a path relative to the including file, to the repository root, or an absolute path."
    )


# ---------------------------------------------------------------------------------------------- loading
def _read_yaml(path: Path) -> dict:
    try:
        with open(path, "r") as f:
            data = yaml.load(f, Loader=yaml.FullLoader)
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"config file {path} is not valid YAML: {err}") from None
    except UnicodeDecodeError as err:
        raise ConfigError(f"config file {path} is not UTF-8 text ({err.reason} at byte {err.start})") from None
    except OSError as err:
        raise ConfigError(f"config file {path} cannot be read ({err.strerror or err})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path}: the top level must be a mapping, got {type(data).__name__}")
    return data


def _expand(node: Any, file: Path | None, stack: tuple[Path, ...]) -> Any:
    """Return ``node`` with every ``_BASE_CONFIG_`` resolved (plain dicts, bases merged under)."""
    if not isinstance(node, dict):
        return node
    own = {k: _expand(v, file, stack) for k, v in node.items()}
    if BASE_KEY not in node:
        return own
    base_value = node[BASE_KEY]
    if not isinstance(base_value, (str, os.PathLike)):
        raise ConfigError(f"{file}: {BASE_KEY} must be a path string, got {base_value!r}")
    base_file = _find_base(str(base_value), file)
    if base_file in stack:
        chain = " -> ".join(str(s) for s in stack + (base_file,))
        raise ConfigError(f"{BASE_KEY} cycle: {chain}; remove one of the includes")
    base = _expand(_read_yaml(base_file), base_file, stack + (base_file,))
    return _deep_merge(base, own)


def _deep_merge(base: dict, over: Mapping) -> dict:
    """``over`` merged into a copy of ``base``: dicts recurse, everything else replaces."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def _tag_origin(node: Any, file: Path | None, prefix: str) -> None:
    if isinstance(node, EasyDict):
        object.__setattr__(node, _ORIGIN_ATTR, (file, prefix))
        for k, v in node.items():
            _tag_origin(v, file, f"{prefix}.{k}" if prefix else str(k))


def merge_new_config(config: EasyDict, new_config: Mapping) -> EasyDict:
    """Merge ``new_config`` into ``config`` in place (upstream's merge rule) and return ``config``.

    Non-mapping values overwrite, mappings merge recursively (missing sections are created). A
    ``_BASE_CONFIG_`` in ``new_config`` is resolved first (relative to the CWD, then :data:`ROOT_DIR`).
    """
    return _merge_into(config, _expand(dict(new_config), None, ()))


def _merge_into(config: EasyDict, tree: Mapping) -> EasyDict:
    for key, val in tree.items():
        if isinstance(val, dict):
            if not isinstance(config.get(key), dict):
                config[key] = EasyDict()
            _merge_into(config[key], val)
        else:
            config[key] = val
    return config


def cfg_from_yaml_file(cfg_file: str | os.PathLike, config: EasyDict) -> EasyDict:
    """Merge the YAML file ``cfg_file`` (with its bases) into ``config`` in place; upstream's signature."""
    path = Path(os.fspath(cfg_file)).expanduser().resolve()
    tree = _expand(_read_yaml(path), path, (path,))
    _merge_into(config, tree)
    _tag_origin(config, path, "")
    return config


def load_config(path: str | os.PathLike, set_cfgs: Sequence[str] | None = None) -> EasyDict:
    """Load an MTR-style config file into a fresh EasyDict.

    Args:
        path: the YAML file; a relative path is taken against the CWD first, then :data:`ROOT_DIR`
            (so ``cfgs/waymo/mtr_base_100pct.yaml`` works from anywhere).
        set_cfgs: optional ``--set`` list ``[KEY, VALUE, KEY, VALUE, ...]`` applied after loading.

    Returns:
        The config with ``ROOT_DIR`` (a :class:`~pathlib.Path`, this repository's root) and
        ``LOCAL_RANK = 0`` set as upstream's global ``cfg`` has them.

    Raises:
        ConfigError: missing file or base, invalid YAML, a base cycle, or a bad override.
    """
    p = Path(os.fspath(path)).expanduser()
    if not p.is_absolute() and not p.is_file() and (ROOT_DIR / p).is_file():
        p = ROOT_DIR / p
    if not p.is_file():
        raise ConfigError(f"config file {path} does not exist (looked in {Path.cwd()} and {ROOT_DIR})")
    cfg = EasyDict()
    cfg.ROOT_DIR = ROOT_DIR
    cfg.LOCAL_RANK = 0
    cfg_from_yaml_file(p, cfg)
    if set_cfgs:
        cfg_from_list(list(set_cfgs), cfg)
    return cfg


# ---------------------------------------------------------------------------------------------- --set
def _literal(text: Any) -> Any:
    if not isinstance(text, str):
        return text
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
        return text


def _coerce(value: Any, current: Any, key: str) -> Any:
    """Convert a parsed override to the type of the value it replaces, or raise :class:`ConfigError`."""
    if current is None:
        return value
    if isinstance(current, bool):
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
    elif isinstance(current, int):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif isinstance(current, float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif isinstance(current, str):
        if isinstance(value, str):
            return value
    elif type(value) is type(current):
        return value
    raise ConfigError(
        f"--set {key}: value {value!r} ({type(value).__name__}) does not match the type of the current "
        f"value {current!r} ({type(current).__name__}); give a {type(current).__name__}"
    )


def _coerce_text(text: str, current: Any, key: str) -> Any:
    """Parse one text item (``'1.5'``, ``'TYPE_VEHICLE'``) against the value it replaces; text replacing a
    string stays text (``'1e-3'`` stays ``'1e-3'``) unless it is a quoted literal."""
    text = text.strip()
    parsed = _literal(text)
    if isinstance(current, str) and not isinstance(parsed, str):
        return text
    return _coerce(parsed, current, key)


def cfg_from_list(set_cfgs: Sequence[str], config: EasyDict) -> EasyDict:
    """Apply ``--set KEY VALUE [KEY VALUE ...]`` overrides to ``config`` in place (upstream semantics).

    - ``KEY`` is a dotted path (``MODEL.MOTION_DECODER.D_MODEL``) whose every part must already exist.
    - ``VALUE`` goes through ``ast.literal_eval`` (falling back to the raw string) and must have the type
      of the current value; ints are accepted for floats, ``true/false`` for bools, any text for strings.
    - A list value may be given as ``a,b,c`` or a literal ``[a, b]``; items take the type of the current
      list's first item.
    - A section (mapping) may be given as ``k:v,k2:v2`` (each ``k`` must exist, values typed like theirs)
      or as a dict literal.

    Raises:
        ConfigError: odd number of items, unknown key (the allowed keys are listed) or a type mismatch.
    """
    items = list(set_cfgs)
    if len(items) % 2 != 0:
        raise ConfigError(f"--set expects KEY VALUE pairs, got an odd number of items: {items}")
    for key, raw in zip(items[0::2], items[1::2]):
        _fill_section_defaults(config, key)
        parts = key.split(".")
        node: Any = config
        for depth, part in enumerate(parts[:-1]):
            if not isinstance(node, dict) or part not in node:
                _unknown(key, ".".join(parts[:depth]), part, node)
            node = node[part]
        leaf = parts[-1]
        if not isinstance(node, dict) or leaf not in node:
            _unknown(key, ".".join(parts[:-1]), leaf, node)
        current = node[leaf]
        value = _literal(raw)
        if isinstance(current, dict):
            if isinstance(value, str):
                pairs = {}
                for item in value.split(","):
                    if ":" not in item:
                        raise ConfigError(f"--set {key}: expected 'k:v,k2:v2' for a section, got {raw!r}")
                    k, v = item.split(":", 1)
                    pairs[k.strip()] = v
            elif isinstance(value, dict):
                pairs = value
            else:
                raise ConfigError(f"--set {key}: a section needs 'k:v,k2:v2' or a dict literal, got {raw!r}")
            for k, v in pairs.items():
                if k not in current:
                    _unknown(f"{key}.{k}", key, k, current)
                sub = f"{key}.{k}"
                current[k] = _coerce_text(v, current[k], sub) if isinstance(v, str) else _coerce(v, current[k], sub)
        elif isinstance(current, (list, tuple)):
            if isinstance(value, str):
                seq = value.split(",")
            elif isinstance(value, (list, tuple)):
                seq = list(value)
            else:
                seq = [value]
            if current:
                proto = current[0]
                seq = [_coerce_text(x, proto, key) if isinstance(x, str) else _coerce(x, proto, key) for x in seq]
            node[leaf] = type(current)(seq) if isinstance(current, tuple) else list(seq)
        else:
            node[leaf] = _coerce_text(raw, current, key) if isinstance(raw, str) else _coerce(value, current, key)
    return config


def _fill_section_defaults(config: Any, key: str) -> None:
    """Before ``--set key``: give a :data:`SECTION_DEFAULTS` section its missing keys' defaults (the key set,
    or every key when the whole section is set), creating the section under an existing parent."""
    import importlib

    for section, target in SECTION_DEFAULTS.items():
        if key != section and not key.startswith(section + "."):
            continue
        *parents, name = section.split(".")
        node = config
        for part in parents:
            if not isinstance(node, dict) or part not in node:
                return
            node = node[part]
        if not isinstance(node, dict) or (name in node and not isinstance(node[name], dict)):
            return
        module, _, function = target.partition(":")
        defaults = getattr(importlib.import_module(module), function)()
        leaf = key[len(section) + 1 :].split(".")[0] if key != section else None
        if leaf is not None and leaf not in defaults and leaf in node.get(name, {}):
            return  # a key the defaults do not cover (a sub-section the config has)
        if name not in node:
            node[name] = EasyDict()
        for k in [leaf] if leaf in defaults else defaults:  # an unknown key: all, so its error lists them
            if k not in node[name]:
                node[name][k] = defaults[k]


def _unknown(full_key: str, parent: str, part: str, node: Any) -> None:
    allowed = sorted(str(k) for k in node) if isinstance(node, dict) else []
    where = parent or "<top level>"
    raise ConfigError(f"--set {full_key}: no key {part!r} under {where}; allowed keys there: {allowed}")


# ---------------------------------------------------------------------------------------------- validation
def config_origin(section: Any) -> tuple[Path | None, str]:
    """``(file, key path)`` a loaded section came from (``(None, '')`` for hand-built dicts)."""
    return getattr(section, _ORIGIN_ATTR, (None, ""))


def key_description(section: Any, key: str) -> str:
    """``'cfgs/waymo/x.yaml: MODEL.MOTION_DECODER.D_MODEL'``-style name of ``section[key]`` for messages."""
    file, prefix = config_origin(section)
    path = f"{prefix}.{key}" if prefix else key
    return f"{file}: {path}" if file is not None else f"config key {path}"


def require(section: Mapping, key: str, types: type | tuple[type, ...] | None = None) -> Any:
    """Return ``section[key]``; raise :class:`ConfigError` naming file and key path if it is missing
    (listing the keys present) or not of ``types``."""
    if key not in section:
        raise ConfigError(
            f"{key_description(section, key)} is required but missing; keys present: {sorted(map(str, section))}"
        )
    value = section[key]
    if types is not None:
        check_type(section, key, types)
    return value


def check_type(section: Mapping, key: str, types: type | tuple[type, ...]) -> Any:
    """Check ``section[key]`` is an instance of ``types`` (bools are not accepted as numbers)."""
    value = section[key]
    allowed = types if isinstance(types, tuple) else (types,)
    ok = isinstance(value, allowed) and not (isinstance(value, bool) and bool not in allowed)
    if not ok:
        names = " or ".join(t.__name__ for t in allowed)
        raise ConfigError(f"{key_description(section, key)} = {value!r}: must be {names}")
    return value


def check_choice(section: Mapping, key: str, allowed: Iterable[Any], default: Any = ...) -> Any:
    """Return ``section[key]`` (or ``default`` when absent and given) if it is one of ``allowed``."""
    allowed = list(allowed)
    if key not in section:
        if default is ...:
            require(section, key)
        return default
    value = section[key]
    if value not in allowed:
        raise ConfigError(f"{key_description(section, key)} = {value!r}: allowed values are {allowed}")
    return value


# ---------------------------------------------------------------------------------------------- logging
def log_config_to_file(cfg: Mapping, pre: str = "cfg", logger: logging.Logger | None = None) -> None:
    """Log every leaf as ``pre.KEY.SUB: value`` and every section as ``pre.KEY = edict()`` (launchers)."""
    log = logger or logging.getLogger(__name__)
    for key, val in cfg.items():
        if isinstance(val, dict):
            log.info(f"\n{pre}.{key} = edict()")
            log_config_to_file(val, pre=f"{pre}.{key}", logger=log)
        else:
            log.info(f"{pre}.{key}: {val}")


def _plain(node: Any) -> Any:
    if isinstance(node, dict):
        return {str(k): _plain(v) for k, v in node.items()}
    if isinstance(node, (list, tuple)):
        return [_plain(v) for v in node]
    if isinstance(node, os.PathLike):
        return os.fspath(node)
    return node


def config_to_yaml(cfg: Mapping) -> str:
    """The fully merged config as YAML text (paths as strings), e.g. to save next to a run's outputs."""
    return yaml.safe_dump(_plain(cfg), sort_keys=False, default_flow_style=None)


def experiment_group_and_tag(cfg_file: str | os.PathLike) -> tuple[str, str]:
    """``(EXP_GROUP_PATH, TAG)`` of a config file, as upstream's launchers name output folders.

    ``TAG`` is the file stem. ``EXP_GROUP_PATH`` is the folder below ``cfgs/`` (``'waymo'`` for
    ``cfgs/waymo/x.yaml``) wherever the file is given from; for a file outside any ``cfgs`` folder it is
    the name of the file's parent folder.
    """
    p = Path(os.fspath(cfg_file)).expanduser().resolve()
    parts = p.parent.parts
    if "cfgs" in parts:
        idx = len(parts) - 1 - parts[::-1].index("cfgs")
        group = "/".join(parts[idx + 1 :])
    else:
        group = p.parent.name
    return group, p.stem
