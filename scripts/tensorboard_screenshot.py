#!/usr/bin/env python
"""Proof that a user sees what we log: a short run, TensorBoard on its events, a screenshot.

Runs a short dam_break_2d with TensorBoard logging, starts `tensorboard --logdir` on a free
local port, waits until it answers, opens the scalars page in headless Chromium (Debian's
`chromium` package) and saves a PNG screenshot.

    python scripts/tensorboard_screenshot.py --out docs/figures/tensorboard_scalars.png
    python scripts/tensorboard_screenshot.py --page custom_scalars --out docs/figures/tensorboard_custom.png
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(url: str, timeout: float) -> None:
    end = time.time() + timeout
    while time.time() < end:
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.5)
    raise RuntimeError(f"TensorBoard did not answer at {url} within {timeout:.0f} s")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "figures", "tensorboard_scalars.png"))
    ap.add_argument("--page", default="scalars&tagFilter=scene0%2F(iterations%7Cresidual%7Cvolume%7Cdensity)",
                    help="TensorBoard dashboard and options after '#': scalars, custom_scalars, images, hparams, ...")
    ap.add_argument("--logdir", help="use these events instead of a fresh run")
    ap.add_argument("--t-end", type=float, default=0.4)
    ap.add_argument("--browser", default=shutil.which("chromium") or shutil.which("chromium-browser") or "chromium")
    ap.add_argument("--size", default="1400,1000")
    ap.add_argument("--wait-ms", type=int, default=15000, help="virtual time the page gets to render")
    args = ap.parse_args(argv)
    if not shutil.which(args.browser) and not os.path.exists(args.browser):
        raise SystemExit(f"no browser at {args.browser!r}: install Debian's chromium (apt-get install chromium)")

    with tempfile.TemporaryDirectory() as tmp:
        logdir = args.logdir
        if logdir is None:
            logdir = os.path.join(tmp, "runs")
            for source in ("DI", "VD+PS"):
                run = os.path.join(logdir, source.replace("+", ""))
                subprocess.run([sys.executable, "-m", "torchsph", "run", "dam_break_2d", "--spacing", "0.04",
                                "--source", source, "--t-end", str(args.t_end), "--out", os.path.join(tmp, source),
                                "--tensorboard", run, "--images-every", "20", "--quiet"], check=True, cwd=ROOT)
        port = free_port()
        tb = subprocess.Popen([sys.executable, "-m", "tensorboard.main", "--logdir", logdir, "--port", str(port),
                               "--host", "127.0.0.1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            wait_for(f"http://127.0.0.1:{port}/", 60)
            os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
            profile = os.path.join(tmp, "chromium-profile")
            subprocess.run([
                args.browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                f"--user-data-dir={profile}", f"--window-size={args.size}", f"--virtual-time-budget={args.wait_ms}",
                f"--screenshot={os.path.abspath(args.out)}", f"http://127.0.0.1:{port}/#{args.page}",
            ], check=True, timeout=180, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        finally:
            tb.terminate()
            tb.wait(timeout=30)
    print(f"screenshot: {os.path.abspath(args.out)}")


if __name__ == "__main__":
    main()
