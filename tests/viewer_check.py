"""Open a recording in the real rerun viewer, headless (Xvfb + Mesa's software Vulkan), and check it.

Used by ``tests/test_viewer.py``, and by hand for the long acceptance runs::

    .venv/bin/python -m tests.viewer_check out/lab/recording.rrd /tmp/shots [--log]

:class:`ViewerSession` starts ``Xvfb`` on a free display and ``rerun`` (``WGPU_BACKEND=vulkan``; the
GL backend cannot draw to the R32Float textures the viewer needs) on a free port, connects with
``rr.Viewer.connect()``, and always kills both again. :func:`check_recording` moves the cursor to
the last scan (paused), saves the whole window and every view as PNG, and returns what it found;
:func:`problems` turns that into a list of failed checks.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

import numpy as np

REPO = Path(__file__).resolve().parent.parent
RERUN = REPO / ".venv" / "bin" / "rerun"
APT_PACKAGES = ("xvfb", "mesa-vulkan-drivers", "libvulkan1")
LAVAPIPE_ICD = Path("/usr/share/vulkan/icd.d/lvp_icd.x86_64.json")
WINDOW = (1600, 1000)  # the README screenshot
WINDOW_FAST = (1280, 800)  # the default suite: the software renderer draws a frame in ~0.6 of the time
START_TIMEOUT_S = 60.0  # viewer up and the recording loaded
SETTLE_S = 2.0  # after moving the cursor, for the software renderer to draw a few frames

# Pixel classes of the screenshots (RGB, 0-255).
BRIGHT_NEUTRAL_MIN = 150  # free (white) and unknown (grey) map cells: every channel above this ...
NEUTRAL_SPREAD = 25  # ... and max - min below this
STRONG_COLOUR_SPREAD = 80  # a pixel whose max - min channel exceeds this is "strongly coloured"
LIT_MIN = 60  # a pixel is "lit" (not the dark background) when its brightest channel exceeds this


def missing_system_packages() -> list[str]:
    """The Debian packages the headless viewer needs that are not installed."""
    missing = []
    if shutil.which("Xvfb") is None:
        missing.append("xvfb")
    if not LAVAPIPE_ICD.exists():
        missing.append("mesa-vulkan-drivers")
    if not any(Path(d).glob("libvulkan.so.1") for d in ("/usr/lib/x86_64-linux-gnu", "/usr/lib64", "/usr/lib")):
        missing.append("libvulkan1")
    return missing


def ensure_system_packages() -> str | None:
    """Install the viewer's system packages when root with apt-get; the reason it cannot, or None."""
    missing = missing_system_packages()
    if not missing:
        return None
    if os.geteuid() != 0 or shutil.which("apt-get") is None:
        return f"the headless viewer needs {', '.join(missing)}: install them (sudo apt-get install {' '.join(APT_PACKAGES)})"
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    for cmd in (["apt-get", "update", "-qq"], ["apt-get", "install", "-y", "-qq", *APT_PACKAGES]):
        done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)
        if done.returncode != 0:
            return f"`{' '.join(cmd)}` failed: {done.stderr.strip()[-300:]}"
    still = missing_system_packages()
    return f"still missing after apt-get: {', '.join(still)}" if still else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _free_display() -> int:
    for n in range(90, 200):
        if not Path(f"/tmp/.X{n}-lock").exists() and not Path(f"/tmp/.X11-unix/X{n}").exists():
            return n
    raise RuntimeError("no free X display number in :90-:199")


def park_pointer(display: str, x: int, y: int) -> bool:
    """Move the X pointer to ``(x, y)`` (libX11's XWarpPointer), off the views so no tooltip shows.

    Xvfb starts with the pointer in the middle of the screen, where the viewer would show the
    hover tooltip of whatever lies under it. Returns False when libX11 cannot be loaded.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("X11") or "libX11.so.6"
    try:
        x11 = ctypes.cdll.LoadLibrary(name)
    except OSError:
        return False
    x11.XOpenDisplay.restype = ctypes.c_void_p
    x11.XOpenDisplay.argtypes = [ctypes.c_char_p]
    x11.XDefaultRootWindow.restype = ctypes.c_ulong
    x11.XDefaultRootWindow.argtypes = [ctypes.c_void_p]
    x11.XWarpPointer.argtypes = (
        [ctypes.c_void_p, ctypes.c_ulong, ctypes.c_ulong]
        + [ctypes.c_int] * 2
        + [ctypes.c_uint] * 2
        + [ctypes.c_int] * 2
    )
    x11.XFlush.argtypes = x11.XCloseDisplay.argtypes = [ctypes.c_void_p]
    dpy = x11.XOpenDisplay(display.encode())
    if not dpy:
        return False
    x11.XWarpPointer(dpy, 0, x11.XDefaultRootWindow(dpy), 0, 0, 0, 0, int(x), int(y))
    x11.XFlush(dpy)
    x11.XCloseDisplay(dpy)
    return True


def _stop(proc: subprocess.Popen | None) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)


class ViewerSession:
    """Xvfb and a rerun viewer showing ``rrd``; both are killed on exit, whatever happens."""

    def __init__(self, rrd: Path, log_dir: Path, window: tuple[int, int] = WINDOW) -> None:
        self.rrd = Path(rrd)
        self.window = window
        self.log_dir = Path(log_dir)
        self.xvfb: subprocess.Popen | None = None
        self.viewer_proc: subprocess.Popen | None = None
        self.viewer = None
        self.startup_s = float("nan")  # viewer process start -> control API answers
        self.load_s = float("nan")  # viewer process start -> recording fully loaded

    def __enter__(self) -> ViewerSession:
        import rerun as rr

        if not self.rrd.is_file():
            raise FileNotFoundError(f"{self.rrd}: no such recording")
        try:
            display = f":{_free_display()}"
            w, h = self.window
            self.xvfb = subprocess.Popen(
                ["Xvfb", display, "-screen", "0", f"{w}x{h}x24", "-nolisten", "tcp"],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            deadline = time.monotonic() + 20
            while not Path(f"/tmp/.X11-unix/X{display[1:]}").exists():
                if self.xvfb.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"Xvfb {display} did not start")
                time.sleep(0.1)
            port = _free_port()
            env = dict(os.environ, DISPLAY=display, WGPU_BACKEND="vulkan")
            self.log_dir.mkdir(parents=True, exist_ok=True)
            t0 = time.monotonic()
            with open(self.log_dir / "viewer.log", "w") as log:
                self.viewer_proc = subprocess.Popen(
                    [
                        str(RERUN),
                        "--port",
                        str(port),
                        "--bind",
                        "127.0.0.1",
                        "--window-size",
                        f"{w}x{h}",
                        str(self.rrd),
                    ],
                    env=env,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                )
            deadline = t0 + START_TIMEOUT_S
            while True:
                if self.viewer_proc.poll() is not None:
                    raise RuntimeError(f"the viewer exited with {self.viewer_proc.returncode}; see {self.log_dir}")
                try:
                    self.viewer = rr.Viewer.connect(f"rerun+http://127.0.0.1:{port}/proxy")
                    state = self.viewer.get_state()
                    break
                except Exception:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.3)
            self.startup_s = time.monotonic() - t0
            while state.loading or not state.recordings or not _scan_timeline(state):
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the recording did not load within {START_TIMEOUT_S:.0f} s")
                time.sleep(0.3)
                state = self.viewer.get_state()
            self.load_s = time.monotonic() - t0
            park_pointer(display, int(0.3 * w), 8)  # on the empty top bar
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.viewer = None
        _stop(self.viewer_proc)
        _stop(self.xvfb)


def _scan_timeline(state):
    for rec in state.recordings:
        for t in rec.timelines:
            if t.name == "scan" and t.end is not None:
                return t
    return None


@dataclass
class ViewResult:
    name: str
    view_class: str
    reports: list[str]
    screenshot: Path | None
    size: tuple[int, int] = (0, 0)
    content_fraction: float = 0.0  # pixels unlike the view's dominant colour
    coloured_fraction: float = float("nan")  # strongly coloured among the lit pixels (map views)
    series_pixels: int = 0  # pixels of the expected series colour (plots)
    walls: dict[str, float] = field(default_factory=dict)  # side -> fraction of lines with a wall pixel
    map_box: tuple[int, int, int, int] | None = None  # bright-neutral bbox (x0, x1, y0, y1), px


@dataclass
class CheckResult:
    rrd: Path
    startup_s: float
    load_s: float
    last_scan: int
    window: Path
    views: list[ViewResult]
    truth: bool

    def to_dict(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k != "views"}
        d["rrd"], d["window"] = str(self.rrd), str(self.window)
        d["views"] = [{**v.__dict__, "screenshot": str(v.screenshot)} for v in self.views]
        return d


def _load(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"), dtype=np.int16)


def content_fraction(img: np.ndarray) -> float:
    """Fraction of pixels that differ (L1 > 60) from the image's most common colour."""
    flat = img.reshape(-1, 3)
    colours, counts = np.unique(flat, axis=0, return_counts=True)
    dominant = colours[np.argmax(counts)]
    return float(np.mean(np.abs(flat - dominant).sum(axis=1) > 60))


def coloured_fraction(img: np.ndarray) -> float:
    """Among the lit pixels, the fraction that is strongly coloured (max - min channel > 80)."""
    lit = img.max(axis=2) > LIT_MIN
    spread = img.max(axis=2) - img.min(axis=2)
    return float(np.mean(spread[lit] > STRONG_COLOUR_SPREAD)) if lit.any() else 1.0


def map_box(img: np.ndarray) -> tuple[int, int, int, int] | None:
    """Bounding box (x0, x1, y0, y1) of the map picture: the bright neutral (free/unknown) pixels."""
    neutral = (img.min(axis=2) > BRIGHT_NEUTRAL_MIN) & (img.max(axis=2) - img.min(axis=2) < NEUTRAL_SPREAD)
    cols = neutral.sum(axis=0) > 0.02 * neutral.shape[0]
    rows = neutral.sum(axis=1) > 0.02 * neutral.shape[1]
    if not cols.any() or not rows.any():
        return None
    xs, ys = np.flatnonzero(cols), np.flatnonzero(rows)
    return int(xs[0]), int(xs[-1]), int(ys[0]), int(ys[-1])


def wall_sides(img: np.ndarray, box: tuple[int, int, int, int], band: float = 0.04) -> dict[str, float]:
    """For each side of ``box``: the fraction of lines along it with a wall pixel within the band.

    A wall pixel is dark (a wall of the map or the plan) or the plan outline's green.
    """
    x0, x1, y0, y1 = box
    sub = img[y0 : y1 + 1, x0 : x1 + 1]
    r, g, b = sub[..., 0], sub[..., 1], sub[..., 2]
    wall = (sub.max(axis=2) < 90) | ((g > r + 40) & (g > b + 20))
    h, w = wall.shape
    bw, bh = max(3, int(band * w)), max(3, int(band * h))
    return {
        "left": float(wall[:, :bw].any(axis=1).mean()),
        "right": float(wall[:, -bw:].any(axis=1).mean()),
        "top": float(wall[:bh, :].any(axis=0).mean()),
        "bottom": float(wall[-bh:, :].any(axis=0).mean()),
    }


def _is_map_view(name: str) -> bool:
    """The top-down map view (the recording names it "Map: ..."; older ones "Map (...)")."""
    return name.startswith("Map") and not name.startswith("Map comparison")


# The colour each plot's series is drawn in (mapping.outputs.recording), by view-name prefix.
SERIES_COLOURS = {
    "Position error": (90, 170, 255),
    "Heading error": (255, 170, 60),
    "Points per gate label": (0, 190, 235),
    "Time per scan": (120, 220, 120),
}


def check_recording(rrd: Path, out_dir: Path, window: tuple[int, int] = WINDOW) -> CheckResult:
    """Open ``rrd`` in a ``window``-sized viewer, go to its last scan (paused), save and measure every view."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with ViewerSession(rrd, out_dir, window) as session:
        v = session.viewer
        last = _scan_timeline(v.get_state()).end
        v.set_time("scan", sequence=int(last), play_state="paused")
        time.sleep(SETTLE_S)
        state = v.get_state()
        window = out_dir / "viewer.png"
        v.save_screenshot(str(window))
        results = []
        for i, view in enumerate(state.views):
            path = out_dir / f"view{i}_{''.join(c if c.isalnum() else '_' for c in view.name)[:40]}.png"
            shot: Path | None = None
            if view.visible:
                try:
                    v.save_screenshot(str(path), view_id=view.view_id)
                    shot = path
                except ConnectionError:  # a view in a tab that is not shown: the viewer has no picture of it
                    shot = None
            r = ViewResult(
                name=view.name,
                view_class=view.view_class,
                reports=[f"{rep.severity}: {rep.summary}" for rep in view.reports],
                screenshot=shot,
            )
            if shot is not None:
                img = _load(shot)
                r.size = (img.shape[1], img.shape[0])
                r.content_fraction = content_fraction(img)
                if _is_map_view(view.name):
                    r.coloured_fraction = coloured_fraction(img)
                    r.map_box = map_box(img)
                    if r.map_box is not None:
                        r.walls = wall_sides(img, r.map_box)
                for prefix, colour in SERIES_COLOURS.items():
                    if view.name.startswith(prefix):
                        r.series_pixels = int((np.abs(img - np.asarray(colour)).sum(axis=2) < 60).sum())
            results.append(r)
        truth = any(r.name.startswith("Position error") for r in results)
        return CheckResult(Path(rrd), session.startup_s, session.load_s, int(last), window, results, truth)


def problems(result: CheckResult, min_wall_fraction: float = 0.6) -> list[str]:
    """The failed checks of a :func:`check_recording` result (empty when all pass)."""
    out = []
    if not result.views:
        out.append("the viewer shows no view")
    for r in result.views:
        if r.reports:
            out.append(f"{r.name}: {'; '.join(r.reports)}")
        if r.screenshot is None:
            out.append(f"{r.name}: not on screen (hidden, or in a tab that is not shown)")
            continue
        if r.content_fraction < 0.02:
            out.append(f"{r.name}: screenshot nearly empty ({r.content_fraction:.3f} of pixels differ)")
        if any(r.name.startswith(p) for p in SERIES_COLOURS) and r.series_pixels < 30:
            out.append(f"{r.name}: its series is not visible ({r.series_pixels} pixels of its colour)")
    maps = [r for r in result.views if _is_map_view(r.name)]
    if len(maps) != 1:
        out.append(f"expected one map view, found {len(maps)}")
    for r in maps:
        if not r.coloured_fraction <= 0.25:
            out.append(f"{r.name}: {r.coloured_fraction:.2f} of the lit pixels strongly coloured (at most 0.25)")
        if r.map_box is None:
            out.append(f"{r.name}: no map picture found")
            continue
        x0, x1, y0, y1 = r.map_box
        w, h = r.size
        if x0 <= 1 or y0 <= 1 or x1 >= w - 2 or y1 >= h - 2:
            out.append(f"{r.name}: the map touches the view's edge (box {r.map_box} in {w}x{h}): cut off")
        for side, frac in r.walls.items():
            if frac < min_wall_fraction:
                out.append(f"{r.name}: outer wall on the {side} found along {frac:.2f} of it (< {min_wall_fraction})")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rrd", type=Path)
    parser.add_argument("out", type=Path, help="folder for the screenshots and check.json")
    parser.add_argument("--min-wall-fraction", type=float, default=0.6)
    args = parser.parse_args(argv)
    reason = ensure_system_packages()
    if reason:
        print(f"viewer_check: {reason}", file=sys.stderr)
        return 2
    result = check_recording(args.rrd, args.out)
    bad = problems(result, args.min_wall_fraction)
    (args.out / "check.json").write_text(json.dumps({**result.to_dict(), "problems": bad}, indent=1))
    print(f"viewer start-up {result.startup_s:.1f} s, recording loaded after {result.load_s:.1f} s")
    for r in result.views:
        extra = f", coloured {r.coloured_fraction:.3f}, walls {r.walls}" if r.walls else ""
        print(f"  {r.name}: content {r.content_fraction:.3f}, series px {r.series_pixels}{extra}, reports {r.reports}")
    print("\n".join(f"FAIL {p}" for p in bad) or "all checks pass")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
