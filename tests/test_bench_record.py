"""Every benchmark record starts with the same header (benchmarks/record.py): the command that
reproduces it, the commit, the date and the machine with its load average."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_a_benchmark_record_says_how_when_where_and_under_what_load(tmp_path):
    out = tmp_path / "plan_search.json"
    args = ["benchmarks/bench_plan_search.py", "--steps", "3000", "--episode-length", "300", "--repeats", "1",
            "--naive-budget", "1", "--skip-vec-baseline", "--out", str(out)]
    done = subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    rec = json.loads(out.read_text())
    assert rec["benchmark"] == "plan_search"
    assert rec["command"].endswith(" ".join(args)), rec["command"]  # the interpreter, then what was typed
    assert re.fullmatch(r"[0-9a-f]{7,}(-dirty)?|unknown", rec["git_rev"])
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\+00:00", rec["date"])
    m = rec["machine"]
    assert m["cpus"] >= 1 and m["python"] == ".".join(map(str, sys.version_info[:3]))
    assert len(m["load_average_start"]) == 3 and len(m["load_average_end"]) == 3
    # the keys this record had before the shared header stay (docs and readers use them)
    assert m["load_average_at_start"] == m["load_average_start"] and "cpu_model" in m and "variants" in rec
