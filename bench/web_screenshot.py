"""The browser view's picture for the docs: `mbc-gcs fly --dry-run MISSION --web 127.0.0.1:0`,
headless Chromium on the printed URL, a screenshot once the flight has reached an iteration.

    python bench/web_screenshot.py [--mission missions/9agents.yaml] [--iteration 60] [--out docs/figures/web.png]
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mission", default="missions/9agents.yaml")
    ap.add_argument("--iteration", type=int, default=60, help="take the picture at this MBC iteration")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "figures" / "web.png")
    ap.add_argument("--chromium", default=shutil.which("chromium"))
    ap.add_argument("--size", default="1400x900", help="the browser window [px]")
    args = ap.parse_args()
    if not args.chromium:
        sys.exit("no Chromium: apt-get install chromium, or --chromium PATH")
    width, height = (int(x) for x in args.size.split("x"))
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp:
        fly = subprocess.Popen([sys.executable, "-m", "mbc_gcs", "fly", "--dry-run", args.mission, "--no-tui", "--web", "127.0.0.1:0",
                                "--logs", tmp], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, cwd=ROOT)
        try:
            assert fly.stderr is not None
            url = None
            for line in fly.stderr:
                if m := re.search(r"web view: (http://\S+)", line):
                    url = m.group(1)
                    break
            if url is None:
                sys.exit("the flight printed no web view URL")
            threading.Thread(target=lambda: [None for _ in fly.stderr or ()], daemon=True).start()
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=args.chromium)
                page = browser.new_page(viewport={"width": width, "height": height})
                page.goto(url)
                page.wait_for_function(f"window.mbcState && window.mbcState.iteration >= {args.iteration}", timeout=300_000)
                page.wait_for_timeout(300)  # the next draw lands
                args.out.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(args.out))
                it = page.evaluate("window.mbcState.iteration")
                browser.close()
        finally:
            fly.terminate()
            fly.wait(60)
    print(f"wrote {args.out} (iteration {it})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
