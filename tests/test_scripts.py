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


def test_bench_tensorboard_tiny():
    out = run_script("bench_tensorboard.py", "--steps", "3", "--spacing", "0.1", "--source", "DI")
    assert "logger time / step time" in out.stdout


def test_tensorboard_screenshot(tmp_path):
    """Starts TensorBoard on a short run and screenshots the scalars page (needs Chromium)."""
    import shutil

    import pytest

    if not (shutil.which("chromium") or shutil.which("chromium-browser")):
        pytest.skip("Debian's chromium is not installed")
    png = tmp_path / "shot.png"
    run_script("tensorboard_screenshot.py", "--t-end", "0.05", "--out", str(png), timeout=400)
    from PIL import Image

    img = Image.open(png)
    assert img.size == (1400, 1000)
    # a rendered page, not a blank one: TensorBoard's orange header is in the top rows
    top = img.convert("RGB").crop((0, 0, 1400, 40)).getcolors(1 << 20)
    assert max(top)[1][0] > 200 and max(top)[1][2] < 100


def test_tensorboard_docs_example_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    text = open(os.path.join(ROOT, "docs", "tensorboard.md")).read()
    code = text.split("```python\n", 1)[1].split("```", 1)[0]
    exec(compile(code, "docs/tensorboard.md", "exec"), {})
    assert os.listdir(tmp_path / "runs" / "tb" / "mine")
