"""The docs check: what README.md and docs/*.md name exists.

- every repository path they name (``mtr_kinematic/...``, ``tools/...``, ``benchmarks/...``, ``scripts/...``,
  ``tests/...``, ``docs/...``, ``cfgs/...``, ``patches/...``, ``requirements/...``; a ``tests/x.py::name`` also
  names a test function) exists, except the paths of an MTR checkout listed in :data:`NOT_OURS`;
- every ``python tools/*.py``, ``python benchmarks/...py`` and ``python -m mtr_kinematic...`` command they show,
  and every ``tools/*.py`` / ``benchmarks/...py`` they name, answers ``--help`` with exit code 0, and every ``--flag`` written after such a command is one of its parser's
  options (hidden ones included);
- README.md has at most :data:`README_MAX_LINES` lines.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path
from typing import Dict, List, Set, Tuple

import pytest

REPO = Path(__file__).resolve().parents[1]
README_MAX_LINES = 250

#: Paths the docs name in an MTR checkout (upstream's tree, or a file the user makes there), not in this repository.
NOT_OURS: Dict[str, str] = {
    "tools/cfgs/waymo/mtr+100_percent_data.yaml": "upstream's config, loaded unchanged (docs/config.md)",
    "tools/eval_utils/eval_utils.py": "an upstream file a patch edits (docs/upstream.md)",
    "tools/scripts/dist_test.sh": "the launcher patch 0003 adds to upstream (docs/upstream.md)",
    "scripts/dist_train.sh": "upstream's launcher, run from the MTR checkout's tools/ (docs/upstream.md)",
    "scripts/dist_test.sh": "the patched upstream launcher, run from the MTR checkout's tools/ (docs/upstream.md)",
    "cfgs/waymo/mtr_f3.yaml": "a config in the MTR checkout's tools/cfgs in the launcher example (docs/upstream.md)",
    "cfgs/waymo/x.yaml": "a placeholder file name in an example error message (docs/config.md)",
}

_TOP = ("mtr_kinematic", "tools", "benchmarks", "scripts", "tests", "docs", "cfgs", "patches", "requirements")
_PATH = re.compile(r"(?<![\w./+-])((?:%s)/[\w./*{}<>+:-]*[\w*}>/])" % "|".join(_TOP))
_COMMAND = re.compile(r"\bpython3? +(-m +(mtr_kinematic(?:\.\w+)*)|((?:tools|benchmarks)/[\w/]+\.py))")
_FLAG = re.compile(r"(?<![\w-])(--[A-Za-z][\w-]*)")
_COMMAND_END = re.compile(r"[`|;#]|&&|\bpython3? ")


def _doc_files() -> List[Path]:
    return [REPO / "README.md"] + sorted((REPO / "docs").glob("*.md"))


def _logical_lines(path: Path) -> List[Tuple[int, str]]:
    """``(first line number, text)``; a line ending in a backslash continues on the next (shell examples)."""
    out: List[Tuple[int, str]] = []
    pending, start = "", 0
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if not pending:
            start = number
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        out.append((start, pending + line))
        pending = ""
    if pending:
        out.append((start, pending))
    return out


def _where(path: Path, line: int) -> str:
    return f"{path.relative_to(REPO)}:{line}"


def named_paths() -> Dict[str, List[str]]:
    """Every repository path the docs name -> where (``file:line``)."""
    found: Dict[str, List[str]] = {}
    for doc in _doc_files():
        for line, text in _logical_lines(doc):
            for m in _PATH.finditer(text):
                found.setdefault(m.group(1).rstrip(".:,"), []).append(_where(doc, line))
    return found


def named_commands() -> Dict[str, Dict[str, List[str]]]:
    """Every command (a script path, or ``-m module``) the docs show -> ``{flag written after it: [where]}``
    (the empty flag ``""`` records where the command itself is named)."""
    found: Dict[str, Dict[str, List[str]]] = {}
    for doc in _doc_files():
        for line, text in _logical_lines(doc):
            for m in _COMMAND.finditer(text):
                command = f"-m {m.group(2)}" if m.group(2) else m.group(3)
                rest = text[m.end() :]
                end = _COMMAND_END.search(rest)
                flags = found.setdefault(command, {})
                flags.setdefault("", []).append(_where(doc, line))
                for flag in _FLAG.findall(rest[: end.start()] if end else rest):
                    flags.setdefault(flag, []).append(_where(doc, line))
    return found


def _missing(path: str) -> bool:
    file_part, _, test_name = path.partition("::")
    if any(c in file_part for c in "<{"):  # a placeholder (``epoch_<N>``, ``{a,b}``): its folder must exist
        file_part = re.split(r"[<{]", file_part, maxsplit=1)[0].rpartition("/")[0]
    if "*" in file_part:
        return not list(REPO.glob(file_part))
    target = REPO / file_part
    if not target.exists():
        return True
    if test_name:
        name = test_name.split("[")[0]
        return not re.search(rf"^\s*def {re.escape(name)}\(", target.read_text(encoding="utf-8"), re.M)
    return False


def test_every_named_path_exists():
    paths = named_paths()
    missing = {p: where for p, where in sorted(paths.items()) if p not in NOT_OURS and _missing(p)}
    assert missing == {}, "paths named in README.md / docs/*.md that are not in the repository: " + json.dumps(
        missing, indent=1
    )


def test_the_paths_that_are_not_ours_are_still_named_and_not_ours():
    """Each exemption is still in the docs (a stale one says something false) and names no file of ours."""
    paths = named_paths()
    assert sorted(p for p in NOT_OURS if p not in paths) == []
    assert sorted(p for p in NOT_OURS if (REPO / p).exists()) == []


def test_the_extractors_find_paths_commands_and_flags(tmp_path, monkeypatch):
    """The control: a made-up doc's path, test id, command, continued line and flags are all found."""
    doc = tmp_path / "README.md"
    doc.write_text(
        "See `tools/demo.py` and `tests/test_docs.py::test_x`.\n"
        "```bash\npython tools/train.py --cfg_file a.yaml \\\n    --epochs 2  # --not_a_flag\n```\n"
        "Run `python -m mtr_kinematic.patches --check` then `python tools/test.py --ckpt x`.\n",
        encoding="utf-8",
    )
    (tmp_path / "docs").mkdir()
    monkeypatch.setattr(sys.modules[__name__], "REPO", tmp_path)
    assert set(named_paths()) == {"tools/demo.py", "tests/test_docs.py::test_x", "tools/train.py", "tools/test.py"}
    commands = named_commands()
    assert {c: sorted(f for f in flags if f) for c, flags in commands.items()} == {
        "tools/train.py": ["--cfg_file", "--epochs"],
        "-m mtr_kinematic.patches": ["--check"],
        "tools/test.py": ["--ckpt"],
    }
    monkeypatch.setattr(sys.modules[__name__], "REPO", Path(__file__).resolve().parents[1])
    assert _missing("tests/test_docs.py::test_every_named_path_exists") is False
    assert _missing("tests/test_docs.py::test_not_there") is True
    assert _missing("tools/not_a_tool.py") is True


# ---------------------------------------------------------------------------------------------- commands
#: Runs each command with ``--help`` in one interpreter (the heavy imports once) and records its parsers' options.
_PROBE = r"""
import argparse, contextlib, io, json, runpy, sys
commands = json.loads(sys.argv[1])
seen = []
_original = argparse.ArgumentParser.parse_known_args

def _options(parser):
    out = set()
    for action in parser._actions:
        out.update(action.option_strings)
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                out |= _options(sub)
    return out

def _recording(self, *args, **kwargs):
    seen.append(self)
    return _original(self, *args, **kwargs)

argparse.ArgumentParser.parse_known_args = _recording
report = {}
base_path, base_modules = list(sys.path), set(sys.modules)
for command in commands:
    seen.clear()
    sys.path[:] = base_path
    for name in set(sys.modules) - base_modules:  # the tools' own top-level modules (bench_checkouts, ...)
        if not name.startswith(("mtr_kinematic", "torch", "numpy")):
            sys.modules.pop(name, None)
    out, err, code = io.StringIO(), io.StringIO(), None
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            if command.startswith("-m "):
                sys.argv = [command[3:], "--help"]
                runpy.run_module(command[3:], run_name="__main__", alter_sys=True)
            else:
                sys.argv = [command, "--help"]
                runpy.run_path(command, run_name="__main__")
    except SystemExit as exc:
        code = exc.code
    except BaseException as exc:  # noqa: BLE001 - reported
        code = f"{type(exc).__name__}: {exc}"
    options = set()
    for parser in seen:
        options |= _options(parser)
    report[command] = {"code": code, "options": sorted(options), "stderr": err.getvalue()[-2000:],
                       "help": out.getvalue()[:200]}
print(json.dumps(report))
"""


def scripts_to_probe() -> List[str]:
    """The commands the docs show, and every ``tools/*.py`` / ``benchmarks/**.py`` they name (a script either way)."""
    named = {p for p in named_paths() if re.fullmatch(r"(tools|benchmarks)/[\w/]+\.py", p) and p not in NOT_OURS}
    return sorted(c for c in set(named_commands()) | named if c.startswith("-m ") or (REPO / c).is_file())


@pytest.fixture(scope="module")
def help_report() -> Dict[str, dict]:
    commands = scripts_to_probe()
    proc = subprocess.run(
        [sys.executable, "-c", _PROBE, json.dumps(commands)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=900,
        env={**__import__("os").environ, "PYTHONPATH": str(REPO)},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_every_named_command_exists():
    missing = {
        c: where[""] for c, where in named_commands().items() if not c.startswith("-m ") and not (REPO / c).is_file()
    }
    assert missing == {}


def test_every_named_command_answers_help(help_report):
    failed = {c: {k: r[k] for k in ("code", "stderr")} for c, r in help_report.items() if r["code"] not in (0, None)}
    assert failed == {}, json.dumps(failed, indent=1)
    no_parser = sorted(c for c, r in help_report.items() if not r["options"])
    assert no_parser == [], "commands whose --help ran no argparse parser"


def test_every_flag_written_after_a_command_is_one_of_its_options(help_report):
    unknown: Dict[str, Dict[str, List[str]]] = {}
    for command, flags in named_commands().items():
        if command not in help_report:
            continue
        options: Set[str] = set(help_report[command]["options"])
        bad = {f: where for f, where in flags.items() if f and f not in options}
        if bad:
            unknown[command] = bad
    assert unknown == {}, "flags the docs give that the command does not have: " + json.dumps(unknown, indent=1)


# ---------------------------------------------------------------------------------------------- README
def test_readme_is_at_most_250_lines():
    lines = (REPO / "README.md").read_text(encoding="utf-8").count("\n")
    assert lines <= README_MAX_LINES, f"README.md has {lines} lines (limit {README_MAX_LINES})"
