"""What the benchmarks that compare this tree with another revision share (``--baseline
REF``): the revision's tree, unpacked beside the run."""

from __future__ import annotations

import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def archive(ref: str, dest: Path) -> Path:
    """The tree of git revision ``ref`` in ``dest`` (``git archive``)."""
    dest.mkdir(parents=True)
    tar = subprocess.run(
        ["git", "-C", str(ROOT), "archive", ref], check=True, capture_output=True
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=tar, check=True)
    return dest
