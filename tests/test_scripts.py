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


def test_bench_solver_tiny(tmp_path):
    path = tmp_path / "solver.json"
    out = run_script("bench_solver.py", "--spacing", "0.3", "--steps", "1", "--warmup", "1", "--dts", "0.004",
                     "--json", str(path), "--anchor-python", "/nonexistent")
    assert "| dt (ms) | code |" in out.stdout
    data = json.loads(path.read_text())
    assert {r["method"] for r in data["results"]} == {"DI", "VD", "VD+PS"}
    assert all(r["iterations"] >= 2 for r in data["results"])


def test_docs_python_example_runs():
    """The example in docs/solver.md is run as written (with a shorter end time)."""
    text = open(os.path.join(ROOT, "docs", "solver.md")).read()
    code = text.split("```python\n", 1)[1].split("```", 1)[0].replace("t_end=0.2", "t_end=0.02")
    exec(compile(code, "docs/solver.md", "exec"), {})
