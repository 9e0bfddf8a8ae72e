"""The patch series for upstream MTR: where the files are, and what each one touches.

The ``.patch`` files live in ``mtr_kinematic/patches/series/`` (package data, so an installed package
finds them; the repository's top-level ``patches/`` links there). They are unified diffs made with
``git diff`` against upstream commit :data:`BASE_COMMIT`, applied in file-name order with ``-p1``. No two
patches touch overlapping lines (their hunks and context are disjoint), so each one also applies or
reverses on its own: the series is checked patch by patch against the checkout as it is.

:func:`parse_patch` reads the headers and hunks (no third-party parser) so that messages can name the
file and the hunk that does not match; :func:`hunk_mismatches` finds those hunks in a checkout.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path
from typing import List, Optional, Tuple

#: upstream sshaoshuai/MTR commit the series is written against ("bugfixed: multi-gpu evaluation bug (#63)")
BASE_COMMIT = "a5ba7bdafa09a1a355cc34f8a895499a2b14ddb3"

_HUNK_RE = re.compile(r"^@@ -(\d+)(?:,(\d+))? \+(\d+)(?:,(\d+))? @@ ?(.*)$")
_NAME_RE = re.compile(r"^\d{4}-[A-Za-z0-9._-]+\.patch$")


def series_dir() -> Path:
    """The folder holding the ``NNNN-name.patch`` files (inside the installed package)."""
    return Path(__file__).resolve().with_name("series")


@dataclasses.dataclass(frozen=True)
class Hunk:
    """One ``@@`` hunk: ``old`` / ``new`` are its lines (context included) before / after the change."""

    file: str
    number: int  # 1-based, within its file
    count: int  # hunks of that file in this patch
    old_start: int
    new_start: int
    header: str  # the text after the second @@ (git puts the enclosing function there)
    old: Tuple[str, ...]
    new: Tuple[str, ...]

    def describe(self, reverse: bool = False) -> str:
        start = self.new_start if reverse else self.old_start
        where = f" in {self.header.strip()}" if self.header.strip() else ""
        return f"{self.file}, hunk {self.number}/{self.count} (line {start}{where})"


@dataclasses.dataclass(frozen=True)
class PatchFile:
    """One patch of the series."""

    name: str
    path: Path
    summary: str  # the first line of its description
    files: Tuple[str, ...]  # paths it touches, relative to the checkout root
    created: Tuple[str, ...]  # files it adds
    hunks: Tuple[Hunk, ...]

    @property
    def number(self) -> str:
        return self.name[:4]


def _strip_prefix(name: str) -> Optional[str]:
    name = name.split("\t", 1)[0]
    if name == "/dev/null":
        return None
    return name[2:] if name[:2] in ("a/", "b/") else name


def parse_patch(path: Path) -> PatchFile:
    """Parse a ``git diff`` style unified diff (the text before the first ``diff --git`` is its description)."""
    text = path.read_text(encoding="utf-8")
    lines = text.split("\n")
    description = []
    for line in lines:
        if line.startswith("diff --git ") or line.startswith("--- "):
            break
        description.append(line)
    summary = next((d[len("Subject:") :].strip() for d in description if d.startswith("Subject:")), path.stem)
    files: List[str] = []
    created: List[str] = []
    raw_hunks: List[Tuple[str, int, int, str, List[str], List[str]]] = []
    old_name: Optional[str] = None
    current: Optional[str] = None
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("--- ") and i + 1 < len(lines) and lines[i + 1].startswith("+++ "):
            old_name = _strip_prefix(line[4:])
            new_name = _strip_prefix(lines[i + 1][4:])
            current = new_name or old_name
            if current is None:
                raise ValueError(f"{path.name}: a file header names /dev/null twice")
            files.append(current)
            if old_name is None:
                created.append(current)
            i += 2
            continue
        m = _HUNK_RE.match(line)
        if m and current is not None:
            old_len = int(m.group(2)) if m.group(2) is not None else 1
            new_len = int(m.group(4)) if m.group(4) is not None else 1
            old: List[str] = []
            new: List[str] = []
            i += 1
            while i < len(lines) and (len(old) < old_len or len(new) < new_len):
                body = lines[i]
                tag, content = (body[:1], body[1:]) if body else (" ", "")
                if tag == " ":
                    old.append(content)
                    new.append(content)
                elif tag == "-":
                    old.append(content)
                elif tag == "+":
                    new.append(content)
                elif tag != "\\":
                    raise ValueError(f"{path.name}: unexpected line {i + 1} inside a hunk of {current}: {body!r}")
                i += 1
            while i < len(lines) and lines[i].startswith("\\"):
                i += 1
            raw_hunks.append((current, int(m.group(1)), int(m.group(3)), m.group(5), old, new))
            continue
        i += 1
    if not files:
        raise ValueError(f"{path.name}: no file headers (--- a/... / +++ b/...) found")
    counts = {f: sum(1 for h in raw_hunks if h[0] == f) for f in files}
    seen: dict = {}
    hunks = []
    for file, old_start, new_start, header, old, new in raw_hunks:
        seen[file] = seen.get(file, 0) + 1
        hunks.append(Hunk(file, seen[file], counts[file], old_start, new_start, header, tuple(old), tuple(new)))
    return PatchFile(path.stem, path, summary, tuple(dict.fromkeys(files)), tuple(created), tuple(hunks))


def load_series(directory: Optional[Path] = None) -> List[PatchFile]:
    """The series in application order (file names ``NNNN-name.patch``, sorted)."""
    folder = Path(directory) if directory is not None else series_dir()
    paths = sorted(p for p in folder.glob("*.patch") if _NAME_RE.match(p.name))
    if not paths:
        raise FileNotFoundError(f"no NNNN-name.patch files in {folder}")
    return [parse_patch(p) for p in paths]


def _contains(haystack: List[str], needle: Tuple[str, ...]) -> bool:
    if not needle:
        return True
    n = len(needle)
    first = needle[0]
    for start in range(len(haystack) - n + 1):
        if haystack[start] == first and tuple(haystack[start : start + n]) == needle:
            return True
    return False


def hunk_mismatches(patch: PatchFile, root: Path, reverse: bool = False) -> List[str]:
    """Descriptions of the hunks whose expected lines are not in the checkout at ``root``.

    A hunk matches when its "before" lines (context and removed lines; for ``reverse`` its "after"
    lines) appear consecutively somewhere in the file: the same test, without fuzz, that ``git apply``
    makes. Used to name the hunk that blocks a patch; the decision itself is the apply tool's.
    """
    problems = []
    for file in patch.files:
        target = root / file
        file_hunks = [h for h in patch.hunks if h.file == file]
        creates = file in patch.created
        if creates and not reverse:
            if target.exists():
                problems.append(f"{file}: the patch creates it, but it already exists")
            continue
        if not target.is_file():
            problems.append(f"{file}: missing")
            continue
        text = target.read_text(encoding="utf-8", errors="surrogateescape").split("\n")
        if text and text[-1] == "":
            text = text[:-1]
        for hunk in file_hunks:
            if not _contains(text, hunk.new if reverse else hunk.old):
                problems.append(hunk.describe(reverse) + ": its lines are not in the file (changed here?)")
    return problems
