"""Apply, reverse and inspect the patch series in an MTR checkout, all or nothing.

Every operation first classifies each patch against the checkout as it is:

- ``applied``: its reverse applies cleanly (the checkout already has it);
- ``pending``: it applies cleanly;
- ``conflict``: neither (the files were edited where the patch changes them, or are missing).

:func:`apply_series` refuses (:data:`EXIT_CONFLICT`, nothing written) if any selected patch is in
conflict, says "already patched" when every one is applied, and otherwise applies the pending ones in
order; if one fails half-way (the checkout changed under it), the ones it applied are reversed again
(:data:`EXIT_ROLLED_BACK`). :func:`reverse_series` is the mirror image. Because no two patches touch
overlapping lines, checking each one against the current checkout is exact (see
:mod:`mtr_kinematic.patches.series`).
"""

from __future__ import annotations

import dataclasses
import shutil
import subprocess
from pathlib import Path
from typing import Iterable, List, Optional, Sequence

from mtr_kinematic.patches.backends import Backend, choose_backend
from mtr_kinematic.patches.series import BASE_COMMIT, PatchFile, hunk_mismatches, load_series

EXIT_OK = 0  # done (applied, already patched, reversed, nothing to reverse; status: all applied)
EXIT_NOT_APPLIED = 1  # status only: some selected patch is not applied (but applies cleanly)
EXIT_BAD_CHECKOUT = 2  # PATH is not an MTR checkout, predates the base commit, bad arguments, no git/patch
EXIT_CONFLICT = 3  # some patch neither applies nor is applied; nothing was changed
EXIT_ROLLED_BACK = 4  # a patch failed while applying; the ones applied in this run were reversed
EXIT_ROLLBACK_FAILED = 5  # ... and reversing them failed too: the checkout is partly patched (listed)

#: files whose presence marks an MTR checkout (upstream layout)
MARKERS = ("mtr/models/motion_decoder/mtr_decoder.py", "mtr/models/context_encoder/mtr_encoder.py", "tools/train.py")


class CheckoutError(ValueError):
    """PATH is not an MTR checkout at or after the base commit."""


@dataclasses.dataclass
class PatchState:
    patch: PatchFile
    state: str  # applied | pending | conflict
    detail: List[str] = dataclasses.field(default_factory=list)  # the blocking files / hunks (conflict)


@dataclasses.dataclass
class Outcome:
    code: int
    lines: List[str]

    def text(self) -> str:
        return "\n".join(self.lines)


# ------------------------------------------------------------------------------------------ checkout
def _git(args: Sequence[str], root: Path) -> subprocess.CompletedProcess:
    git = shutil.which("git")
    assert git is not None
    return subprocess.run(
        [git, "-C", str(root), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, universal_newlines=True
    )


def check_checkout(root: Path) -> List[str]:
    """Validate ``root``; return notes on how it was checked. Raises :class:`CheckoutError`.

    A git work tree of its own must contain :data:`BASE_COMMIT` in HEAD's history (``git merge-base
    --is-ancestor``); one whose history lacks the commit (a fork with rewritten history, a shallow
    clone) or a plain folder is accepted on its files: the per-patch checks decide.
    """
    if not root.is_dir():
        raise CheckoutError(f"{root}: no such directory")
    missing = [m for m in MARKERS if not (root / m).is_file()]
    if missing:
        raise CheckoutError(f"{root} is not an MTR checkout: missing {', '.join(missing)}")
    short = BASE_COMMIT[:7]
    if shutil.which("git") is None or not (root / ".git").exists():
        return [f"{root}: not a git work tree of its own; checking its files against each patch"]
    top = _git(["rev-parse", "--show-toplevel"], root)
    if top.returncode != 0 or Path(top.stdout.strip()).resolve() != root.resolve():
        return [f"{root}: not the top of a git work tree; checking its files against each patch"]
    if _git(["cat-file", "-e", f"{BASE_COMMIT}^{{commit}}"], root).returncode != 0:
        return [
            f"{root}: commit {short} is not in this repository (a fork or a shallow clone); "
            "checking its files against each patch"
        ]
    if _git(["merge-base", "--is-ancestor", BASE_COMMIT, "HEAD"], root).returncode == 0:
        return [f"{root}: HEAD contains the base commit {short}"]
    if _git(["merge-base", "--is-ancestor", "HEAD", BASE_COMMIT], root).returncode == 0:
        raise CheckoutError(
            f"{root}: HEAD predates the base commit {short}; update the checkout "
            f"(git pull, or git checkout {short}) and run again"
        )
    return [f"{root}: HEAD has diverged from {short} (a fork); checking its files against each patch"]


# ------------------------------------------------------------------------------------------ classify
def classify(patch: PatchFile, root: Path, backend: Backend) -> PatchState:
    """Is ``patch`` applied, pending or in conflict in ``root``?"""
    ok_forward, msg_forward = backend.run(patch.path, root, reverse=False, check=True)
    if ok_forward:
        return PatchState(patch, "pending")
    ok_reverse, _ = backend.run(patch.path, root, reverse=True, check=True)
    if ok_reverse:
        return PatchState(patch, "applied")
    detail = hunk_mismatches(patch, root) or [line for line in msg_forward.splitlines() if line.strip()][:6]
    return PatchState(patch, "conflict", detail)


def select(series: List[PatchFile], only: Optional[Iterable[str]]) -> List[PatchFile]:
    """The patches named by ``only`` (numbers such as ``0001`` or full names), all when None."""
    if not only:
        return series
    wanted = [w.strip() for w in only if w.strip()]
    chosen = [p for p in series if p.number in wanted or p.name in wanted]
    unknown = [w for w in wanted if not any(w in (p.number, p.name) for p in series)]
    if unknown:
        raise CheckoutError(f"unknown patch(es) {unknown}; the series: {[p.name for p in series]}")
    return chosen


def _conflict_lines(states: List[PatchState], action: str) -> List[str]:
    lines = [f"refusing to {action}: nothing was changed"]
    for s in states:
        if s.state == "conflict":
            lines.append(f"  {s.patch.name}.patch does not apply and is not applied:")
            lines.extend(f"    {d}" for d in s.detail)
    lines.append(
        "  (resolve these files, e.g. git checkout -- FILE or merge by hand, then run again; "
        "--only NNNN applies a subset)"
    )
    return lines


# ------------------------------------------------------------------------------------------ operations
def _classified(root, backend_name, only, patches_dir):
    """Validate ``root`` and classify the selected patches: (root, notes, backend, states), or an Outcome."""
    try:
        root = Path(root).expanduser().resolve()
        notes = check_checkout(root)
        backend = choose_backend(backend_name)
        chosen = select(load_series(patches_dir), only)
    except (CheckoutError, FileNotFoundError, ValueError, RuntimeError) as err:
        return Outcome(EXIT_BAD_CHECKOUT, [f"error: {err}"])
    return root, notes, backend, [classify(p, root, backend) for p in chosen]


def status(root, backend: str = "auto", only=None, patches_dir=None) -> Outcome:
    """Report every patch's state; exit code 0 when all selected patches are applied."""
    found = _classified(root, backend, only, patches_dir)
    if isinstance(found, Outcome):
        return found
    root, notes, be, states = found
    lines = notes + [f"{s.state:9s} {s.patch.name}.patch  {s.patch.summary}" for s in states]
    for s in states:
        lines.extend(f"    {d}" for d in s.detail)
    if any(s.state == "conflict" for s in states):
        return Outcome(EXIT_CONFLICT, lines + ["some patches conflict with this checkout (see above)"])
    if all(s.state == "applied" for s in states):
        return Outcome(EXIT_OK, lines + ["patched: every patch is applied"])
    return Outcome(
        EXIT_NOT_APPLIED,
        lines + [f"not (fully) patched: `python -m mtr_kinematic.patches apply {root}` applies the rest"],
    )


def _run_all(be: Backend, root: Path, patches: List[PatchFile], reverse: bool, verb: str) -> Outcome:
    done: List[PatchFile] = []
    lines: List[str] = []
    for p in patches:
        ok, msg = be.run(p.path, root, reverse=reverse, check=False)
        if ok:
            done.append(p)
            lines.append(f"{verb} {p.name}.patch")
            continue
        lines.append(
            f"error: {p.name}.patch failed while {'reversing' if reverse else 'applying'} "
            f"(the checkout changed since the check?): {msg}"
        )
        undo_failed = []
        for q in reversed(done):
            ok_undo, msg_undo = be.run(q.path, root, reverse=not reverse, check=False)
            if not ok_undo:
                undo_failed.append(f"{q.name}.patch ({msg_undo})")
        if undo_failed:
            lines.append(
                "error: could not undo "
                + ", ".join(undo_failed)
                + "; these stay "
                + ("applied" if not reverse else "reversed")
                + ": fix them by hand"
            )
            return Outcome(EXIT_ROLLBACK_FAILED, lines)
        lines.append(f"rolled back the {len(done)} patch(es) of this run: the checkout is as before")
        return Outcome(EXIT_ROLLED_BACK, lines)
    return Outcome(EXIT_OK, lines)


def _change(root, reverse: bool, backend: str, only, dry_run: bool, patches_dir) -> Outcome:
    """Apply (or reverse) every selected patch that is pending (or applied): all of them or none."""
    found = _classified(root, backend, only, patches_dir)
    if isinstance(found, Outcome):
        return found
    root, notes, be, states = found
    if any(s.state == "conflict" for s in states):
        return Outcome(
            EXIT_CONFLICT, notes + _conflict_lines(states, "reverse the series" if reverse else "apply the series")
        )
    todo_state, verb = ("applied", "reverse") if reverse else ("pending", "apply")
    todo = [s.patch for s in states if s.state == todo_state]
    if reverse:
        todo.reverse()  # last first
    if not todo:
        done = (
            f"not patched: none of the {len(states)} patches is applied in {root}"
            if reverse
            else f"already patched: all {len(states)} patches are applied in {root}"
        )
        return Outcome(EXIT_OK, notes + [done])
    if not reverse and len(todo) < len(states):
        notes.append("already applied: " + ", ".join(s.patch.name for s in states if s.state == "applied"))
    if dry_run:
        return Outcome(EXIT_OK, notes + [f"would {verb} {p.name}.patch" for p in todo])
    out = _run_all(be, root, todo, reverse=reverse, verb=verb + "d" if reverse else "applied")
    if out.code == EXIT_OK:
        out.lines.append(f"{'unpatched' if reverse else 'patched'} {root} ({be.name})")
    out.lines = notes + out.lines
    return out


def apply_series(root, backend: str = "auto", only=None, dry_run: bool = False, patches_dir=None) -> Outcome:
    """Apply the (selected) series to ``root``: all of it or nothing; see the module docstring."""
    return _change(root, False, backend, only, dry_run, patches_dir)


def reverse_series(root, backend: str = "auto", only=None, dry_run: bool = False, patches_dir=None) -> Outcome:
    """Reverse the applied patches of the (selected) series, last first: all of them or none."""
    return _change(root, True, backend, only, dry_run, patches_dir)
