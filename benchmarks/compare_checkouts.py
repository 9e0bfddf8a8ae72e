"""The old path of ``benchmarks/dev/compare_checkouts.py`` (a developer tool); runs that file, with the same arguments.

    python benchmarks/dev/compare_checkouts.py --help
"""
from pathlib import Path

__file__ = str(Path(__file__).resolve().parent / "dev" / "compare_checkouts.py")  # the tool finds its siblings from here
exec(compile(Path(__file__).read_text(encoding="utf-8"), __file__, "exec"))
