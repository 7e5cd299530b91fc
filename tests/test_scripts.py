"""The scripts under scripts/ run with tiny options and produce their output."""

import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_script(name, *args, timeout=300):
    out = subprocess.run(
        [sys.executable, os.path.join(ROOT, "scripts", name), *args],
        capture_output=True, text=True, timeout=timeout, cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return out


def test_bench_neighbors_tiny(tmp_path):
    path = tmp_path / "nb.json"
    out = run_script("bench_neighbors.py", "--sizes", "500,1000", "--repeats", "1", "--json", str(path))
    assert "| N | backend |" in out.stdout and "scaling exponent" in out.stdout.lower()
    data = json.loads(path.read_text())
    by = {(r["backend"], r["size"]): r for r in data["results"]}
    assert by[("cell_list", 1000)]["pairs"] == by[("brute_force", 1000)]["pairs"] > 0
