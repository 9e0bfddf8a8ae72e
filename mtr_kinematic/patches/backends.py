"""The programs that check and apply one patch: ``git apply`` (preferred) or GNU ``patch``.

Both work on a plain folder as well as on a git work tree. ``git apply`` is used whenever ``git`` is on
PATH: it never applies with fuzz, and with ``GIT_CEILING_DIRECTORIES`` set to the checkout's parent it
treats a folder that is not itself a repository as plain files (instead of resolving paths against
some enclosing repository). GNU ``patch`` is the fallback when git is missing, run with ``--fuzz=0``
so it is as strict as git. Working-tree files only: the git index is never touched.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path
from typing import List, Optional, Tuple

BACKENDS = ("auto", "git", "patch")


class BackendError(RuntimeError):
    """No usable program, or an unknown backend name."""


class Backend:
    """Check / apply / reverse one patch file in a checkout (``-p1`` paths)."""

    name = "base"

    def command(self, patch: Path, root: Path, reverse: bool, check: bool) -> List[str]:
        raise NotImplementedError

    def env(self, root: Path) -> dict:
        return dict(os.environ)

    def run(self, patch: Path, root: Path, reverse: bool = False, check: bool = False) -> Tuple[bool, str]:
        """Run it; return (succeeded, the program's messages)."""
        proc = subprocess.run(
            self.command(Path(patch).resolve(), root, reverse, check),
            cwd=str(root),
            env=self.env(root),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            universal_newlines=True,
        )
        return proc.returncode == 0, proc.stdout.strip()


class GitApply(Backend):
    name = "git"

    def __init__(self, git: str) -> None:
        self.git = git

    def command(self, patch, root, reverse, check):
        cmd = [self.git, "apply", "-p1", "--whitespace=nowarn"]
        if reverse:
            cmd.append("--reverse")
        if check:
            cmd.append("--check")
        return cmd + [str(patch)]

    def env(self, root):
        env = dict(os.environ)
        env["GIT_CEILING_DIRECTORIES"] = str(Path(root).resolve().parent)
        for key in ("GIT_DIR", "GIT_WORK_TREE", "GIT_INDEX_FILE"):
            env.pop(key, None)
        return env


class GnuPatch(Backend):
    name = "patch"

    def __init__(self, patch: str) -> None:
        self.patch = patch

    def command(self, patch, root, reverse, check):
        cmd = [
            self.patch,
            "-p1",
            "--batch",
            "--forward",
            "--fuzz=0",
            "--silent",
            "--no-backup-if-mismatch",
            "--reject-file=-",
            "-i",
            str(patch),
        ]
        if reverse:
            cmd.append("--reverse")
        if check:
            cmd.append("--dry-run")
        return cmd


def choose_backend(name: str = "auto") -> Backend:
    """``git`` when available (or asked for), else GNU ``patch``; :class:`BackendError` if neither is there."""
    if name not in BACKENDS:
        raise BackendError(f"backend {name!r}; allowed values: {list(BACKENDS)}")
    git: Optional[str] = shutil.which("git") if name in ("auto", "git") else None
    if git:
        return GitApply(git)
    if name == "git":
        raise BackendError("backend 'git' asked for, but git is not on PATH")
    tool = shutil.which("patch")
    if tool:
        return GnuPatch(tool)
    raise BackendError("neither git nor GNU patch is on PATH: install one of them (e.g. apt-get install git)")
