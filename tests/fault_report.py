"""What the fault and fuzz tests injected, for the summary at the end of a pytest run (tests/conftest.py)."""

from __future__ import annotations

from collections import defaultdict
from typing import DefaultDict, List

#: category -> what was injected and survived (or tried and handled)
REPORT: DefaultDict[str, List[str]] = defaultdict(list)


def record(category: str, item: str) -> None:
    """Note one injected fault / fuzzed input / checked refusal under ``category``."""
    REPORT[category].append(item)
