#!/usr/bin/python3
"""The HTML viewer rendered by headless Chromium: is the figure actually drawn, and where it should be?

    /usr/bin/python3 tests/viewer/run_viewer_test.py --binary build/examples/flowcomotion \
        [--golden-dir ../shared/golden] [--save-screenshot docs/viewer.png] [--keep DIR]

Writes a viewer page with `flowcomotion view` for a golden SMPL-22 clip, then, in Chromium
(`--headless --no-sandbox --disable-gpu ...`, 800x600):
  1. screenshots frame 20 with and without the skeleton (URL flag skeleton=0) and reads the page's camera
     (eye, target, field of view; <body data-camera>) from the DOM;
  2. projects the clip's joints of frame 20 itself (pinhole camera, numpy) and checks the pixels that differ
     between the two renders: there must be many; nearly all must lie on the projected bones, their floor
     shadow or the head; and every projected bone must be covered along its length;
  3. checks the ground grid (drawn pixels in the canvas without the skeleton, more of them near the camera
     than far away: perspective), the caption text and the controls band, both in the DOM and as pixels;
  4. plays the page under a virtual-time budget of 2 s and checks it reached frame 40 +- 2 (20 fps);
  5. sends the canvas a simulated mouse drag and checks the camera orbited by the drag's angle.
The golden directory comes from FCM_GOLDEN_DIR when set, else --golden-dir. A missing Chromium is a failure
(scripts/setup.sh installs it). PNGs are decoded here with zlib and numpy (no imaging library needed).
"""
import argparse
import html as htmllib
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import zlib

import numpy as np

FRAME = 20
SIZE = (800, 600)
CLIP = "dataset-2_walk-turn-left_normal_001"
PLAY_CLIP = "dataset-2_wave-right-hand_normal_001"  # 125 frames: 2 s of playback does not wrap
CAPTION = "a person walks forward and turns to the left"
PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19]
HEAD = 15


class Failure(Exception):
    pass


def check(cond, msg):
    if not cond:
        raise Failure(msg)


# ---------------------------------------------------------------------------------------------------------
# PNG decoding (8-bit greyscale/RGB/RGBA, non-interlaced: what Chromium writes)
# ---------------------------------------------------------------------------------------------------------

def decode_png(path):
    data = open(path, "rb").read()
    check(data[:8] == b"\x89PNG\r\n\x1a\n", f"{path}: not a PNG")
    pos, idat, header = 8, [], None
    while pos < len(data):
        n = int.from_bytes(data[pos:pos + 4], "big")
        kind = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + n]
        pos += 12 + n
        if kind == b"IHDR":
            header = body
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
    w, h = int.from_bytes(header[0:4], "big"), int.from_bytes(header[4:8], "big")
    depth, colour, interlace = header[8], header[9], header[12]
    check(depth == 8 and colour in (0, 2, 6) and interlace == 0,
          f"{path}: unsupported PNG (depth {depth}, colour type {colour}, interlace {interlace})")
    bpp = {0: 1, 2: 3, 6: 4}[colour]
    raw = np.frombuffer(zlib.decompress(b"".join(idat)), np.uint8).reshape(h, 1 + w * bpp)
    out = np.zeros((h, w * bpp), np.uint8)
    prev = np.zeros(w * bpp, np.int32)
    for y in range(h):
        f, line = raw[y, 0], raw[y, 1:].astype(np.int32)
        if f == 0:
            cur = line
        elif f == 1:  # Sub: a running sum per channel
            cur = np.cumsum(line.reshape(w, bpp), axis=0).reshape(-1) & 255
        elif f == 2:  # Up
            cur = (line + prev) & 255
        elif f in (3, 4):  # Average, Paeth: sequential along the row
            cur = line.copy()
            p = prev
            for x in range(w * bpp):
                a = int(cur[x - bpp]) if x >= bpp else 0
                b = int(p[x])
                if f == 3:
                    pred = (a + b) >> 1
                else:
                    c = int(p[x - bpp]) if x >= bpp else 0
                    pa, pb, pc = abs(b - c), abs(a - c), abs(a + b - 2 * c)
                    pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                cur[x] = (int(cur[x]) + pred) & 255
        else:
            raise Failure(f"{path}: bad PNG filter type {f} on row {y}")
        out[y] = cur
        prev = cur.astype(np.int32)
    img = out.reshape(h, w, bpp)
    if bpp == 1:
        img = np.repeat(img, 3, axis=2)
    return img[:, :, :3]


# ---------------------------------------------------------------------------------------------------------
# Chromium
# ---------------------------------------------------------------------------------------------------------

def chromium_binary():
    for name in ("chromium", "chromium-browser", "google-chrome"):
        p = shutil.which(name)
        if p:
            return p
    raise Failure("Chromium not found: install the Debian package 'chromium' (scripts/setup.sh does)")


def chromium(url, screenshot=None, dump_dom=False, budget_ms=None):
    profile = tempfile.mkdtemp(prefix="fcm-chromium-")
    try:
        cmd = [chromium_binary(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
               "--disable-component-update", "--no-first-run", f"--user-data-dir={profile}",
               f"--window-size={SIZE[0]},{SIZE[1]}"]
        if screenshot:
            cmd.append(f"--screenshot={screenshot}")
        if dump_dom:
            cmd.append("--dump-dom")
        if budget_ms is not None:
            cmd.append(f"--virtual-time-budget={budget_ms}")
        cmd.append(url)
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        check(p.returncode == 0, f"chromium exited {p.returncode}: {p.stderr[-2000:]}")
        if screenshot:
            check(os.path.exists(screenshot), f"chromium wrote no screenshot: {p.stderr[-2000:]}")
        return p.stdout
    finally:
        shutil.rmtree(profile, ignore_errors=True)


def body_data(dom):
    m = re.search(r"<body([^>]*)>", dom)
    check(m is not None, "no <body> in the dumped DOM")
    attrs = {k: htmllib.unescape(v) for k, v in re.findall(r'(data-[a-z-]+)="([^"]*)"', m.group(1))}
    check("data-camera" in attrs and "data-frame" in attrs, f"the page published no state: {m.group(0)[:300]}")
    return int(attrs["data-frame"]), json.loads(attrs["data-camera"]), attrs


def element_text(dom, element_id):
    m = re.search(r'<[a-z]+ id="%s"[^>]*>(.*?)</' % element_id, dom, re.S)
    check(m is not None, f"no #{element_id} in the DOM")
    return htmllib.unescape(re.sub(r"<[^>]+>", "", m.group(1)))


# ---------------------------------------------------------------------------------------------------------
# Projection, independent of the page's JavaScript
# ---------------------------------------------------------------------------------------------------------

class Camera:
    def __init__(self, cam, canvas_rect):
        self.eye = np.array(cam["eye"], float)
        target = np.array(cam["target"], float)
        f = target - self.eye
        self.f = f / np.linalg.norm(f)
        r = np.cross(self.f, [0.0, 1.0, 0.0])
        self.r = r / np.linalg.norm(r)
        self.u = np.cross(self.r, self.f)
        self.left, self.top, self.w, self.h = canvas_rect
        self.focal = (self.h / 2) / math.tan(math.radians(cam["fov_y"]) / 2)

    def depth(self, p):
        return float(np.dot(np.asarray(p, float) - self.eye, self.f))

    def project(self, p):
        d = np.asarray(p, float) - self.eye
        x, y, z = d @ self.r, d @ self.u, d @ self.f
        check(z > 0.05, "a joint is behind the camera")
        return np.array([self.left + self.w / 2 + self.focal * x / z, self.top + self.h / 2 - self.focal * y / z])


def segment_distance(px, a, b):
    """Distance of pixel centres px [N, 2] to the segment a-b."""
    ab = b - a
    t = np.clip(((px - a) @ ab) / max(float(ab @ ab), 1e-12), 0, 1)
    return np.linalg.norm(px - (a + t[:, None] * ab), axis=1)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--binary", required=True)
    ap.add_argument("--golden-dir", default="")
    ap.add_argument("--save-screenshot", default="", help="also copy the frame-20 screenshot here")
    ap.add_argument("--keep", default="", help="keep the page and screenshots in this directory")
    args = ap.parse_args()
    golden_root = os.environ.get("FCM_GOLDEN_DIR") or args.golden_dir
    if not golden_root or not os.path.isdir(golden_root):
        print(f"FAIL: golden directory {golden_root!r} not found: set FCM_GOLDEN_DIR or configure with "
              "-DFCM_GOLDEN_DIR=DIR", file=sys.stderr)
        return 1
    golden = os.path.join(golden_root, "humanml3d")
    work = args.keep or tempfile.mkdtemp(prefix="fcm-viewer-test-")
    os.makedirs(work, exist_ok=True)
    passed = []
    try:
        run_checks(args, golden, work, passed)
    except Failure as e:
        for name in passed:
            print(f"ok    {name}")
        print(f"FAIL  {e}")
        print(f"viewer test failed after {len(passed)} passing checks" + (f" (files in {work})" if args.keep else ""))
        return 1
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    for name in passed:
        print(f"ok    {name}")
    print(f"all {len(passed)} viewer checks passed")
    return 0


def run_checks(args, golden, work, passed):
    page = os.path.join(work, "viewer.html")
    src = os.path.join(golden, CLIP + ".joints.npy")
    p = subprocess.run([args.binary, "view", src, "--caption", CAPTION, "-o", page], capture_output=True, text=True)
    check(p.returncode == 0, f"flowcomotion view failed: {p.stderr.strip()}")
    joints = np.load(src).astype(np.float64)  # (68, 22, 3)
    url = "file://" + page

    # 1. Renders with and without the skeleton, and the page's camera.
    shot, bare = os.path.join(work, "frame.png"), os.path.join(work, "bare.png")
    dom = chromium(f"{url}?frame={FRAME}", screenshot=shot, dump_dom=True)
    chromium(f"{url}?frame={FRAME}&skeleton=0", screenshot=bare)
    frame, cam, attrs = body_data(dom)
    check(frame == FRAME and attrs.get("data-playing") == "false", f"page shows frame {frame}, expected {FRAME}, paused")
    img, ref = decode_png(shot), decode_png(bare)
    check(img.shape == (SIZE[1], SIZE[0], 3) and ref.shape == img.shape, f"screenshot shape {img.shape}")
    passed.append("page renders in headless Chromium, paused at the requested frame")

    # The dump ran at the browser's window size minus its chrome; the screenshot at exactly SIZE. The flex
    # layout gives every extra pixel of height to the canvas, the header and controls keep theirs.
    c, vp = cam["canvas"], cam["viewport"]
    check(vp["width"] == SIZE[0] and c["width"] == SIZE[0], f"viewport {vp}, canvas {c}: expected the full width")
    rect = (c["left"], c["top"], c["width"], c["height"] + (SIZE[1] - vp["height"]))
    top, bottom = int(math.ceil(rect[1])), int(math.floor(rect[1] + rect[3]))
    bg = ref[top + 2, 2].astype(int)
    check(np.all(np.abs(ref[top + 1:top + 10].astype(int) - bg) <= 2), "the canvas's top rows (sky) are not uniform")
    white = np.array([255, 255, 255])
    check(np.all(ref[top - 3, :20] == white) and np.all(ref[bottom + 3, :8] == white) and np.any(bg != white),
          f"the canvas rows {top}..{bottom} are not between the white caption and controls bands")
    passed.append(f"canvas occupies rows {top}..{bottom} between the caption and the controls")

    # 2. The figure, where an independent projection puts it.
    diff = np.abs(img.astype(int) - ref.astype(int)).max(axis=2) > 40
    ys, xs = np.nonzero(diff)
    check(len(xs) > 1500, f"only {len(xs)} pixels differ with and without the skeleton: the figure is not drawn")
    camera = Camera(cam, rect)
    pose = joints[FRAME]
    floor_y = float(joints[:, :, 1].min())
    check(abs(cam["floor_y"] - floor_y) < 1e-3, f"page floor {cam['floor_y']} vs the clip's lowest joint {floor_y}")
    proj = np.array([camera.project(pt) for pt in pose])
    shadow = np.array([camera.project([pt[0], floor_y, pt[2]]) for pt in pose])
    head_c = camera.project(pose[HEAD] + [0, 0.09, 0])
    head_r = camera.focal * 0.1 / camera.depth(pose[HEAD] + [0, 0.09, 0])
    pix = np.stack([xs + 0.5, ys + 0.5], axis=1)
    near = np.full(len(pix), np.inf)
    for j, pj in enumerate(PARENTS):
        if pj < 0:
            continue
        near = np.minimum(near, segment_distance(pix, proj[pj], proj[j]))
        near = np.minimum(near, segment_distance(pix, shadow[pj], shadow[j]))
    near = np.minimum(near, np.maximum(np.linalg.norm(pix - head_c, axis=1) - head_r, 0))
    inside = float(np.mean(near <= 10))
    check(inside >= 0.99, f"only {inside:.1%} of the drawn pixels lie within 10 px of the projected skeleton")
    x0, y0 = proj.min(axis=0)
    x1, y1 = proj.max(axis=0)
    check(y1 - y0 > 150, f"the projected body is only {y1 - y0:.0f} px tall")
    passed.append(f"{len(xs)} drawn pixels, {inside:.1%} of them on the independently projected skeleton "
                  f"(body {x1 - x0:.0f} x {y1 - y0:.0f} px)")
    for j, pj in enumerate(PARENTS):
        if pj < 0:
            continue
        samples = [proj[pj] + s * (proj[j] - proj[pj]) for s in np.linspace(0.1, 0.9, 9)]
        for s in samples:
            x, y = int(s[0]), int(s[1])
            check(diff[max(y - 3, 0):y + 4, max(x - 3, 0):x + 4].any(),
                  f"bone {pj}-{j}: nothing drawn near its projection at ({x}, {y})")
    passed.append("every projected bone is drawn along its whole length")

    # 3. Grid, caption, controls.
    canvas_ref = ref[top:bottom].astype(int)
    grid = np.abs(canvas_ref - bg).max(axis=2) > 12
    check(grid.sum() > 3000, f"only {grid.sum()} grid pixels in the canvas without the skeleton")
    rows = grid.sum(axis=1)
    first = int(np.argmax(rows > 0))
    # The ground's horizon (its points at infinity) is at H/2 - f tan(pitch): nothing of a ground grid may be
    # above it, nor above the projection of the grid square's corners (12 m wide around the target, snapped
    # to its 0.5 m lines).
    horizon = rect[3] / 2 - camera.focal * math.tan(cam["pitch"])
    gx, gz = (round(v / 0.5) * 0.5 for v in (cam["target"][0], cam["target"][2]))
    corners = [camera.project([gx + sx * 6, floor_y, gz + sz * 6])[1] - rect[1] for sx in (-1, 1) for sz in (-1, 1)
               if camera.depth([gx + sx * 6, floor_y, gz + sz * 6]) > 0.05]
    check(first >= horizon - 1 and first >= min(corners) - 2,
          f"the grid starts at canvas row {first}, above the horizon ({horizon:.0f}) or its far corners ({min(corners):.0f})")
    check(rows[-20:].min() > 0, "no grid in front of the figure")
    passed.append(f"ground grid drawn below the horizon (from row {first}; horizon {horizon:.0f}, far corner "
                  f"{min(corners):.0f}) to the bottom ({grid.sum()} pixels)")
    check(element_text(dom, "caption") == CAPTION, f"caption in the DOM: {element_text(dom, 'caption')!r}")
    band = img[:top].astype(int)
    check((band.max(axis=2) < 110).sum() > 150, "no caption text drawn above the canvas")
    readout = element_text(dom, "readout")
    check(readout.startswith(f"frame {FRAME + 1} / {joints.shape[0]}"), f"readout {readout!r}")
    check('id="play"' in dom and 'id="slider"' in dom and 'max="%d"' % (joints.shape[0] - 1) in dom,
          "play button or slider (0..T-1) missing")
    controls = img[bottom:].astype(int)
    check((controls.max(axis=2) < 110).sum() > 150, "no controls drawn below the canvas")
    passed.append(f"caption {CAPTION!r}, readout {readout!r}, play button and slider present and drawn")
    if args.save_screenshot:
        shutil.copyfile(shot, args.save_screenshot)

    # 4. Playback at 20 fps under virtual time.
    play_page = os.path.join(work, "play.html")
    p = subprocess.run([args.binary, "view", os.path.join(golden, PLAY_CLIP + ".joints.npy"), "-o", play_page],
                       capture_output=True, text=True)
    check(p.returncode == 0, f"flowcomotion view failed: {p.stderr.strip()}")
    frame, _, attrs = body_data(chromium("file://" + play_page, dump_dom=True, budget_ms=2000))
    check(attrs.get("data-playing") == "true" and 38 <= frame <= 42,
          f"after 2 s of virtual time the page is at frame {frame} (playing={attrs.get('data-playing')}), expected 40 +- 2")
    passed.append(f"plays at 20 fps (frame {frame} after 2 s)")

    # 5. Orbit by mouse drag: 100 px right turns the yaw by -0.8 rad, 50 px down raises the pitch by 0.4.
    _, cam2, _ = body_data(chromium(f"{url}?frame={FRAME}&drag=100,50", dump_dom=True))
    check(abs(cam2["yaw"] - (cam["yaw"] - 0.8)) < 1e-9 and abs(cam2["pitch"] - (cam["pitch"] + 0.4)) < 1e-9,
          f"drag moved the camera to yaw {cam2['yaw']:.3f}, pitch {cam2['pitch']:.3f} from {cam['yaw']:.3f}, {cam['pitch']:.3f}")
    off = np.array(cam2["eye"]) - np.array(cam2["target"])
    want = cam2["distance"] * np.array([math.cos(cam2["pitch"]) * math.sin(cam2["yaw"]), math.sin(cam2["pitch"]),
                                        math.cos(cam2["pitch"]) * math.cos(cam2["yaw"])])
    check(np.allclose(off, want, atol=1e-9), f"camera eye offset {off} is not the orbit position {want}")
    check(np.allclose(cam2["target"], cam["target"], atol=1e-12), "dragging moved the camera target")
    passed.append("a mouse drag orbits the camera about its target")


if __name__ == "__main__":
    sys.exit(main())
