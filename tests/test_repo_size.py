"""The committed model and behaviour files stay within the size budgets the README states.

A clone carries every bundle and behaviour-policy file ever committed, so growth is a cost every user
pays on `git clone`; the budgets make adding one a decision (README, "What is where").
"""

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MB = 1_000_000


def _budget(folder: str) -> int:
    """The budget the README writes for ``folder`` ("size budget: N MB")."""
    readme = (ROOT / "README.md").read_text()
    m = re.search(rf"`{re.escape(folder)}/`[^\n]*(?:\n  [^\n]*)*?size budget: (\d+) MB", readme)
    assert m, f"README.md states no size budget for {folder}/"
    return int(m.group(1)) * MB


def _committed_bytes(folder: str) -> int:
    files = subprocess.run(["git", "-C", str(ROOT), "ls-files", folder], capture_output=True, text=True,
                           check=True).stdout.split()
    return sum((ROOT / f).stat().st_size for f in files if (ROOT / f).is_file())


def test_exported_models_and_behaviour_policies_stay_within_their_budgets():
    for folder in ("exported_models", "behaviour_policies"):
        used, budget = _committed_bytes(folder), _budget(folder)
        assert 0 < used <= budget, f"{folder}/ holds {used / MB:.1f} MB of committed files, over its {budget / MB:.0f} MB budget"
