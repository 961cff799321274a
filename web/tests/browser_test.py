#!/usr/bin/env python3
"""Browser test of Scout's page against a live server, with Debian's Chromium driven by Playwright.

It starts `scout-server` (mapping allowed, the built page from web/dist), streams a generated
sequence into a mapping session with `scout stream --realtime --keep-open`, opens the page and
checks what a user sees: the session appears and its frame counter rises, the trajectory grows,
dragging the viewer brings a new render that differs from the one before, the u_map view renders,
and the PLY download is a PLY file. Screenshots go to the artefacts folder (the README's
screenshot is the one taken there at 1280x720).

    pip install playwright==1.66.0 && apt-get install chromium   # no `playwright install`
    npm --prefix web ci && npm --prefix web run build
    cargo build -p scout-server -p scout-client
    python3 web/tests/browser_test.py --bin-dir target/debug --artifacts web/test-artifacts

Exits non-zero with a message on the first failed check; every wait has a timeout.
"""

from __future__ import annotations

import argparse
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from playwright.sync_api import Page, sync_playwright

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = "/usr/bin/chromium"
# As root in a sandbox without a network: no sandboxing, no background connections to Google.
CHROMIUM_FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync"]
# Generous: the CI machine has 2 CPU cores and maps on them.
WAIT_MS = 180_000


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port: int, server: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise SystemExit(f"scout-server exited with {server.returncode} before listening")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.2)
    raise SystemExit(f"scout-server did not listen on port {port} within {timeout_s} s")


def number(page: Page, selector: str) -> int:
    text = page.locator(selector).first.text_content() or "0"
    return int(text.strip() or 0)


def passed(message: str) -> None:
    print(f"ok: {message}")


def check(condition: bool, message: str) -> None:
    if not condition:
        raise SystemExit(f"browser test failed: {message}")
    print(f"ok: {message}")


def canvas_pixels(page: Page, selector: str) -> str:
    return page.eval_on_selector(selector, "c => c.toDataURL()")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bin-dir", type=Path, default=REPO / "target/debug", help="where scout and scout-server are")
    parser.add_argument("--artifacts", type=Path, default=REPO / "web/test-artifacts", help="screenshots and logs")
    parser.add_argument("--chromium", default=CHROMIUM, help="the Chromium binary (default: Debian's)")
    args = parser.parse_args()

    page_dir = REPO / "web/dist"
    if not (page_dir / "index.html").is_file():
        raise SystemExit("web/dist is not built: npm --prefix web ci && npm --prefix web run build")
    for binary in ("scout", "scout-server"):
        if not (args.bin_dir / binary).is_file():
            raise SystemExit(f"{args.bin_dir / binary} is missing: cargo build -p scout-server -p scout-client")
    args.artifacts.mkdir(parents=True, exist_ok=True)

    work = Path(tempfile.mkdtemp(prefix="scout-browser-"))
    sequence = work / "walk"
    subprocess.run([str(args.bin_dir / "scout"), "synth", "--preset", "dynamic_walk", "--frames", "150",
                    "--out", str(sequence)], check=True, stdout=subprocess.DEVNULL)
    port = free_port()
    config = work / "scout.toml"
    config.write_text(f'listen = "127.0.0.1:{port}"\nmetrics_listen = ""\n\n[mapping]\nenabled = "auto"\n\n'
                      f'[web]\ndir = "{page_dir}"\n')
    server_log = open(args.artifacts / "server.log", "w")
    server = subprocess.Popen([str(args.bin_dir / "scout-server"), "--config", str(config)],
                              stdout=server_log, stderr=subprocess.STDOUT)
    try:
        wait_for_port(port, server, 60)
        url = f"http://127.0.0.1:{port}/"
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=args.chromium, headless=True, args=CHROMIUM_FLAGS)
            context = browser.new_context(viewport={"width": 1280, "height": 720}, accept_downloads=True)
            page = context.new_page()
            console = []
            page.on("console", lambda m: console.append(f"{m.type}: {m.text}"))
            page.goto(url)
            try:
                exercise(page, browser, url, args, work, sequence)
            except BaseException:
                page.screenshot(path=str(args.artifacts / "failure.png"), full_page=True)
                print(f"error banner: {page.text_content('#error')!r}; viewer: {page.text_content('#viewer-status')!r}")
                raise
            finally:
                (args.artifacts / "console.log").write_text("\n".join(console))
            browser.close()
    finally:
        stop(STREAM)
        server.terminate()
        try:
            server.wait(timeout=60)
        except subprocess.TimeoutExpired:
            server.kill()
        shutil.rmtree(work, ignore_errors=True)
    print(f"browser test passed; screenshots in {args.artifacts}")


STREAM: list[subprocess.Popen] = []


def stop(processes: list[subprocess.Popen]) -> None:
    for process in processes:
        if process.poll() is None:
            process.terminate()
            process.wait(timeout=30)


def exercise(page: Page, browser, url: str, args: argparse.Namespace, work: Path, sequence: Path) -> None:
    page.wait_for_selector("#connection:text('live')", timeout=30_000)
    check(page.locator("#no-sessions").is_visible(), "the page loads and says there are no sessions")

    stream_log = open(args.artifacts / "stream.log", "w")
    stream = subprocess.Popen(
        [str(args.bin_dir / "scout"), "stream", "--server", url.rstrip("/"), "--tum", str(sequence),
         "--out", str(work / "est.txt"), "--realtime", "--keep-open", "--quiet",
         "--set", "mapping.enabled=true"],
        stdout=stream_log, stderr=subprocess.STDOUT)
    STREAM.append(stream)

    row = page.locator("#sessions tbody tr").first
    row.wait_for(timeout=60_000)
    passed("the streaming session appears in the list")
    page.wait_for_function("() => Number(document.querySelector('#sessions td.frames')?.textContent) > 0",
                           timeout=WAIT_MS)
    first = number(page, "#sessions td.frames")
    page.wait_for_function(
        f"() => Number(document.querySelector('#sessions td.frames')?.textContent) > {first}",
        timeout=WAIT_MS)
    check(number(page, "#sessions td.frames") > first, "its frame counter rises")

    row.click()
    page.wait_for_selector("#session-panel:not([hidden])", timeout=10_000)
    page.wait_for_function("() => Number(document.querySelector('#trajectory-top').dataset.points) > 1",
                           timeout=WAIT_MS)
    points = int(page.eval_on_selector("#trajectory-top", "c => c.dataset.points"))
    page.wait_for_function(
        f"() => Number(document.querySelector('#trajectory-top').dataset.points) > {points}",
        timeout=WAIT_MS)
    passed("the trajectory grows")
    page.wait_for_function(
        "() => (document.querySelector('#session-stages')?.textContent || '').includes('motion-only BA')",
        timeout=WAIT_MS)
    passed("the session view shows the BA tracker's time per frame by stage")

    page.wait_for_selector("#viewer-panel:not([hidden])", timeout=10_000)
    page.wait_for_function("() => Number(document.querySelector('#viewer').dataset.renders) >= 1",
                           timeout=WAIT_MS)
    before = canvas_pixels(page, "#viewer")
    renders = int(page.eval_on_selector("#viewer", "c => c.dataset.renders"))
    page.locator("#viewer").scroll_into_view_if_needed()
    box = page.locator("#viewer").bounding_box()
    assert box is not None
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(cx, cy)
    page.mouse.down()
    for step in range(1, 11):
        page.mouse.move(cx + 12 * step, cy + 4 * step)
    page.mouse.up()
    page.wait_for_function(
        f"() => Number(document.querySelector('#viewer').dataset.renders) > {renders}", timeout=WAIT_MS)
    after = canvas_pixels(page, "#viewer")
    check(after != before, "dragging the viewer brings a new render that differs from the previous one")
    page.screenshot(path=str(args.artifacts / "viewer-dragged.png"))

    renders = int(page.eval_on_selector("#viewer", "c => c.dataset.renders"))
    page.select_option("#viewer-mode", "depth")
    page.wait_for_function(
        f"() => Number(document.querySelector('#viewer').dataset.renders) > {renders} "
        "&& document.querySelector('#viewer').dataset.mode === 'depth'", timeout=WAIT_MS)
    status = (page.text_content("#viewer-status") or "").strip()
    check("depth" in status and status.endswith(" m"), f"the viewer shows depth ({status!r})")

    renders = int(page.eval_on_selector("#viewer", "c => c.dataset.renders"))
    page.select_option("#viewer-mode", "u_map")
    page.wait_for_function(
        f"() => Number(document.querySelector('#viewer').dataset.renders) > {renders} "
        "&& document.querySelector('#viewer').dataset.mode === 'u_map'", timeout=WAIT_MS)
    check("u_map" in (page.text_content("#viewer-status") or ""), "the viewer shows u_map")
    page.screenshot(path=str(args.artifacts / "viewer-u_map.png"))

    with page.expect_download(timeout=WAIT_MS) as download:
        page.click("#download-ply")
    ply = work / "map.ply"
    download.value.save_as(str(ply))
    header = ply.read_bytes()[:4096].split(b"end_header")[0].decode("ascii", "replace")
    check(header.startswith("ply\n") and "element vertex" in header, "the PLY download parses as a PLY header")
    vertices = int(header.split("element vertex")[1].split()[0])
    check(vertices > 0, f"the PLY holds {vertices} Gaussians")

    # The README's screenshot: the whole stream tracked, its uncertainty maps shown, the viewer
    # back at the newest keyframe in colour.
    STREAM[0].wait(timeout=WAIT_MS / 1000)
    page.wait_for_selector("#u-track-figure:not(.empty)", timeout=WAIT_MS)
    page.wait_for_function("() => document.querySelector('#keyframe-color').naturalWidth > 0", timeout=WAIT_MS)
    passed("the session view shows the newest keyframe's colour and its u_track")
    renders = int(page.eval_on_selector("#viewer", "c => c.dataset.renders"))
    page.select_option("#viewer-mode", "rgb")
    page.click("#viewer-latest")
    page.wait_for_function(
        f"() => Number(document.querySelector('#viewer').dataset.renders) > {renders}", timeout=WAIT_MS)
    page.evaluate("() => window.scrollTo(0, 0)")
    page.screenshot(path=str(args.artifacts / "page-1280x720.png"))

    phone = browser.new_context(viewport={"width": 390, "height": 844})
    small = phone.new_page()
    small.goto(url)
    small.wait_for_selector("#sessions tbody tr", timeout=30_000)
    overflow = small.evaluate("() => document.documentElement.scrollWidth - window.innerWidth")
    check(overflow <= 1, f"the page fits a phone-sized screen (overflow {overflow} px)")
    small.screenshot(path=str(args.artifacts / "page-phone.png"), full_page=True)


if __name__ == "__main__":
    sys.exit(main())
