"""Every page of a pipeline run and of a sweep, checked in a real browser (headless Chromium).

The pages are opened at 1400 px in Debian's ``chromium`` (``.ci/run`` installs it when it is
missing), driven through the DevTools protocol over a pipe (``--remote-debugging-pipe``: no
driver, no extra package).  For each page the browser's own DOM says: every image decodes
(and no raster figure is narrower than 1000 px), every link resolves (files on disk, anchors in
the page), nothing overflows 1400 px horizontally, the verdict box is there and says its answer,
no table header is a raw snake_case key.  Screenshots of each page land in the test's temporary
folder, their paths printed, for a person to look at.
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import re
import select
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import unquote, urlparse

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data"
WIDTH = 1400


def _chromium():
    return shutil.which("chromium") or shutil.which("chromium-browser")


class Browser:
    """Headless Chromium driven by the DevTools protocol over ``--remote-debugging-pipe``:
    commands are JSON messages ended by NUL on the child's fd 3, answers and events on fd 4."""

    def __init__(self, exe, width=WIDTH, height=900, timeout=90.0):
        self.width, self.height, self.timeout = width, height, timeout
        cmd_r, self._cmd_w = os.pipe()
        self._ev_r, ev_w = os.pipe()
        hi_r = fcntl.fcntl(cmd_r, fcntl.F_DUPFD, 10)  # out of the way of fds 3 and 4
        hi_w = fcntl.fcntl(ev_w, fcntl.F_DUPFD, 10)
        os.close(cmd_r)
        os.close(ev_w)

        def child():
            os.dup2(hi_r, 3)
            os.dup2(hi_w, 4)

        self._profile = tempfile.mkdtemp(prefix="dsd_chromium_")
        self.log = open(Path(self._profile) / "stderr.txt", "wb")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [
                exe,
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-background-networking",
                "--disable-extensions",
                "--disable-sync",
                "--no-first-run",
                "--hide-scrollbars",
                "--mute-audio",
                "--disable-dev-shm-usage",
                f"--user-data-dir={self._profile}",
                "--remote-debugging-pipe",
                f"--window-size={width},{height}",
                "about:blank",
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=self.log,
            preexec_fn=child,
            close_fds=False,
        )
        os.close(hi_r)
        os.close(hi_w)
        self._buf, self._id, self._events = b"", 0, []
        target = self.call("Target.createTarget", url="about:blank")["targetId"]
        self.session = self.call("Target.attachToTarget", targetId=target, flatten=True)[
            "sessionId"
        ]
        self.call("Page.enable", session=True)
        self.call(
            "Emulation.setDeviceMetricsOverride",
            session=True,
            width=width,
            height=height,
            deviceScaleFactor=1,
            mobile=False,
        )

    def _read(self, deadline):
        while b"\0" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("chromium did not answer in time")
            if select.select([self._ev_r], [], [], left)[0]:
                chunk = os.read(self._ev_r, 1 << 20)
                if not chunk:
                    raise RuntimeError("chromium closed its DevTools pipe")
                self._buf += chunk
        msg, self._buf = self._buf.split(b"\0", 1)
        return json.loads(msg)

    def call(self, method, session=False, **params):
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params}
        if session:
            msg["sessionId"] = self.session
        os.write(self._cmd_w, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + self.timeout
        while True:
            r = self._read(deadline)
            if r.get("id") == self._id:
                if "error" in r:
                    raise RuntimeError(f"{method}: {r['error']}")
                return r.get("result", {})
            self._events.append(r)

    def open(self, path: Path):
        self._events.clear()
        self.call("Page.navigate", session=True, url=path.resolve().as_uri())
        deadline = time.monotonic() + self.timeout
        while not any(e.get("method") == "Page.loadEventFired" for e in self._events):
            self._events.append(self._read(deadline))

    def js(self, expr):
        r = self.call(
            "Runtime.evaluate", session=True, expression=expr, returnByValue=True, awaitPromise=True
        )
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expr[:80]}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def screenshots(self, stem: Path, step=2000) -> list[Path]:
        """The whole page in slices of ``step`` px (PNG), top first."""
        height = int(self.js("document.documentElement.scrollHeight"))
        out = []
        for k, y in enumerate(range(0, height, step)):
            clip = {
                "x": 0,
                "y": y,
                "width": self.width,
                "height": min(step, height - y),
                "scale": 1,
            }
            data = self.call(
                "Page.captureScreenshot",
                session=True,
                format="png",
                captureBeyondViewport=True,
                clip=clip,
            )["data"]
            p = stem.with_name(f"{stem.name}_{k + 1}.png")
            p.write_bytes(base64.b64decode(data))
            out.append(p)
        return out

    def close(self):
        try:
            self.call("Browser.close")
            self.proc.wait(15)
        except Exception:
            self.proc.kill()
            self.proc.wait()
        os.close(self._cmd_w)
        os.close(self._ev_r)
        self.log.close()
        shutil.rmtree(self._profile, ignore_errors=True)


#: What the browser reports about the open page.
_PROBE = (
    """(async () => {
  const imgs = Array.from(document.images);
  const decoded = await Promise.all(imgs.map(i => i.decode().then(() => true, () => false)));
  return {
    scrollWidth: document.documentElement.scrollWidth,
    wide: Array.from(document.querySelectorAll('body *'))
      .filter(e => e.getBoundingClientRect().right > %d + 1).map(e => e.tagName).slice(0, 5),
    images: imgs.map((i, k) => ({ok: decoded[k] && i.naturalWidth > 0, w: i.naturalWidth,
                                 raster: i.currentSrc.startsWith('data:image/png') ||
                                         /\\.png$/i.test(i.currentSrc),
                                 src: i.currentSrc.slice(0, 60)})),
    links: Array.from(document.links).map(a => a.href),
    ids: Array.from(document.querySelectorAll('[id]')).map(e => e.id),
    verdict: (document.querySelector('#verdict') || {innerText: ''}).innerText,
    headers: Array.from(document.querySelectorAll('th')).map(t => t.innerText),
    text: document.body.innerText,
  };
})()"""
    % WIDTH
)


def _broken_links(page: Path, info) -> list[str]:
    bad = []
    for href in info["links"]:
        u = urlparse(href)
        if u.scheme != "file":
            bad.append(f"{href}: not a local file link")
            continue
        target = Path(unquote(u.path))
        if not target.exists():
            bad.append(f"{href}: no such file")
        elif u.fragment and target.resolve() == page.resolve() and u.fragment not in info["ids"]:
            bad.append(f"{href}: no element with id {u.fragment!r}")
    return bad


def _check_page(
    browser: Browser,
    page: Path,
    shots: Path,
    *,
    min_images: int,
    verdict_words,
    back_link: bool,
    names_as_headers=(),
):
    browser.open(page)
    info = browser.js(_PROBE)
    name = "_".join(page.relative_to(shots.parent / "out").with_suffix("").parts)
    paths = browser.screenshots(shots / name)
    with_paths = f"{page}: screenshots {', '.join(map(str, paths))}"
    assert info["scrollWidth"] <= WIDTH, (with_paths, info["scrollWidth"], info["wide"])
    assert len(info["images"]) >= min_images, with_paths
    for im in info["images"]:
        assert im["ok"], (with_paths, im)
        if im["raster"]:
            assert im["w"] >= 1000, (with_paths, im)
    assert not _broken_links(page, info), (with_paths, _broken_links(page, info))
    assert len(info["verdict"]) > 80, (with_paths, info["verdict"])
    for w in verdict_words:
        assert w in info["verdict"], (with_paths, w, info["verdict"])
    # a header is words and a unit, not a raw key (log names may stand as headers)
    raw = [
        h
        for h in info["headers"]
        if re.search(r"\b[a-z0-9]+_[a-z0-9_]+\b", h) and h not in names_as_headers
    ]
    assert not raw, (with_paths, raw)
    if back_link:
        assert any(urlparse(h).path.endswith("/out/index.html") for h in info["links"]), with_paths
    return paths, info


@pytest.fixture(scope="module")
def pages(tmp_path_factory, pipeline_out):
    """The shared pipeline run (``pipeline_out``) and a sweep over every shipped log (the rig
    fixing R_M, which the log without current needs), through the command line as a person
    runs them."""
    base = tmp_path_factory.mktemp("pages")
    shutil.copytree(pipeline_out, base / "out")
    env = dict(
        os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"
    )
    dsd = [sys.executable, "-m", "dsd_cli"]
    rig = (DATA / "rig.toml").read_text()
    rig = re.sub(r"^\[fixed\].*$", '[fixed]\n"motor.R_M" = 2.3', rig, flags=re.M)
    (base / "rig_R.toml").write_text(rig)
    logs = sorted(str(p) for p in (DATA / "logs").glob("*.csv"))
    subprocess.run(
        dsd
        + [
            "sweep",
            "identify",
            *logs,
            "--rig",
            str(base / "rig_R.toml"),
            "-o",
            str(base / "out" / "sweep"),
            "--serial",
            "--quiet",
        ],
        check=True,
        env=env,
        cwd=base,
        timeout=900,
    )
    return base


@pytest.mark.slow
def test_pages_in_chromium(pages, capsys):
    exe = _chromium()
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed (.ci/run installs Debian's package)")
        pytest.skip("chromium is not installed here (apt-get install chromium)")
    out = pages / "out"
    logs = sorted((DATA / "logs").glob("*.csv"))
    shots = pages / "screenshots"
    shots.mkdir(exist_ok=True)
    browser = Browser(exe)
    printed = []
    try:
        p, info = _check_page(
            browser,
            out / "index.html",
            shots,
            min_images=2,
            verdict_words=("Held-out", "Validation", "Monte-Carlo"),
            back_link=False,
        )
        printed += p
        assert "Stage times" in info["text"]
        for href in (
            "identification/index.html",
            "validation/report.html",
            "validation/metrics.json",
            "validation/logs/",
        ):
            assert any(h.endswith("/out/" + href) for h in info["links"]), href
        p, info = _check_page(
            browser,
            out / "identification" / "index.html",
            shots,
            min_images=3,
            verdict_words=("Held-out", "white"),
            back_link=True,
        )
        printed += p
        p, info = _check_page(
            browser,
            out / "validation" / "report.html",
            shots,
            min_images=8,
            verdict_words=("backstepping", "Robustness", "Monte-Carlo", "outside"),
            back_link=True,
        )
        printed += p
        assert any(h.endswith("/validation/metrics.json") for h in info["links"])
        assert any(h.endswith("/validation/logs/") for h in info["links"])
        # the motor constant +20 % case is flagged in words (the reference is infeasible)
        assert "motor constant +20%" in info["verdict"]
        p, info = _check_page(
            browser,
            out / "sweep" / "index.html",
            shots,
            min_images=5,
            verdict_words=("spread",),
            back_link=False,
            names_as_headers=[Path(x).stem for x in logs],
        )
        printed += p
        assert "motor.b_M left out of the spread" in info["verdict"]
    finally:
        browser.close()
        with capsys.disabled():
            print(f"\nbrowser screenshots ({len(printed)}):")
            for p in printed:
                print(f"  {p}")
