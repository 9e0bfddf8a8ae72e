"""``python -m mtr_kinematic.patches {apply,reverse,status,list} ...``: see :mod:`mtr_kinematic.patches`."""

from __future__ import annotations

import argparse
import sys
from typing import List, Optional

from mtr_kinematic.patches import tool
from mtr_kinematic.patches.backends import BACKENDS
from mtr_kinematic.patches.series import BASE_COMMIT, load_series, series_dir

EPILOG = f"""exit codes:
  {tool.EXIT_OK}  done (applied / already patched / reversed / not patched; status: every patch applied)
  {tool.EXIT_NOT_APPLIED}  status: some patch is not applied yet (it applies cleanly)
  {tool.EXIT_BAD_CHECKOUT}  PATH is not an MTR checkout, predates {BASE_COMMIT[:7]}, bad arguments, or no git / patch
  {tool.EXIT_CONFLICT}  a patch neither applies nor is applied (named with its file and hunk): nothing changed
  {tool.EXIT_ROLLED_BACK}  a patch failed half-way; this run's patches were reversed: nothing changed
  {tool.EXIT_ROLLBACK_FAILED}  ... and undoing failed: the message lists what is left applied
"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m mtr_kinematic.patches",
        description=f"Apply mtr_kinematic's patch series (against sshaoshuai/MTR {BASE_COMMIT[:7]}) to an MTR "
        "checkout, all or nothing.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command")
    for name, text in (
        ("apply", "apply the series (all, or --only); nothing if any patch conflicts"),
        ("reverse", "reverse the applied patches, last first"),
        ("status", "show which patches are applied, pending or in conflict"),
    ):
        cmd = sub.add_parser(
            name, help=text, description=text, epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter
        )
        cmd.add_argument("path", metavar="PATH", help="the MTR checkout (its root: holds mtr/ and tools/)")
        cmd.add_argument(
            "--only",
            default=None,
            help="comma-separated patch numbers or names, e.g. 0001,0002 (default: the whole series)",
        )
        cmd.add_argument(
            "--backend",
            choices=BACKENDS,
            default="auto",
            help="program that applies the patches: git apply (auto when git is installed) or GNU patch",
        )
        if name != "status":
            cmd.add_argument("--dry-run", action="store_true", help="check only, change nothing")
    sub.add_parser("list", help="list the series and the folder it is read from")
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return tool.EXIT_BAD_CHECKOUT
    if args.command == "list":
        print(f"series in {series_dir()} (against {BASE_COMMIT}):")
        for p in load_series():
            print(f"  {p.name}.patch  {p.summary}  [{', '.join(p.files)}]")
        return tool.EXIT_OK
    only = args.only.split(",") if args.only else None
    if args.command == "status":
        outcome = tool.status(args.path, backend=args.backend, only=only)
    elif args.command == "apply":
        outcome = tool.apply_series(args.path, backend=args.backend, only=only, dry_run=args.dry_run)
    else:
        outcome = tool.reverse_series(args.path, backend=args.backend, only=only, dry_run=args.dry_run)
    stream = sys.stdout if outcome.code in (tool.EXIT_OK, tool.EXIT_NOT_APPLIED) else sys.stderr
    print(outcome.text(), file=stream)
    return outcome.code


if __name__ == "__main__":
    sys.exit(main())
