#!/usr/bin/python3
"""End-to-end tests of the `flowcomotion` tool: every good path against real data, every bad path.

    /usr/bin/python3 tests/cli/run_cli_tests.py --binary build/examples/flowcomotion \
        [--data-dir ../shared/data] [--golden-dir ../shared/golden] [-k SUBSTRING]

The data and golden directories come from FCM_DATA_DIR / FCM_GOLDEN_DIR in the environment when set,
otherwise from the command line (CMake passes its configured defaults, ${PROJECT_SOURCE_DIR}/../shared/*).
Missing data is a failure, never a skip.

Good paths: golden HumanML3D features from golden joints (1e-4, contacts exact), recovery of joints from
features, the BVH import of a real Bandai clip against the golden joints, the --fps rules, BVH export and
re-import, the HTML viewer's self-containedness. Bad paths: for every malformed input or misuse, the exit
status (1 data/I-O, 2 usage), exactly one line "flowcomotion: error: ..." on stderr naming the problem, no
OUT file, no temporary file, and an existing OUT left byte-identical.
"""
import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import traceback

import numpy as np

ARGS = None
DATA = None
GOLDEN = None  # .../golden/humanml3d
SCRATCH = None
TESTS = []

CLIPS = ["dataset-2_walk-turn-left_normal_001", "dataset-2_wave-right-hand_normal_001",
         "dataset-1_run_normal_001", "dataset-1_walk-back_normal_001"]
TOL = 1e-4  # the golden README's suggested tolerance for continuous features and positions


def test(fn):
    TESTS.append(fn)
    return fn


class Failure(Exception):
    pass


def check(cond, msg):
    if not cond:
        raise Failure(msg)


def run(*args, timeout=120):
    p = subprocess.run([ARGS.binary, *map(str, args)], capture_output=True, text=True, timeout=timeout)
    return p.returncode, p.stdout, p.stderr


def workdir(name):
    d = os.path.join(SCRATCH, name)
    os.makedirs(d, exist_ok=True)
    return d


def ok(*args):
    rc, out, err = run(*args)
    check(rc == 0, f"`flowcomotion {' '.join(map(str, args))}` exited {rc}: {err.strip()}")
    check(err == "", f"stderr of a successful run is not empty: {err!r}")
    return out


def bvh(clip):
    ds = clip.split("_")[0]
    return os.path.join(DATA, "bandai", ds, "data", clip + ".bvh")


def golden(name):
    return os.path.join(GOLDEN, name)


def load(path, shape=None):
    a = np.load(path)
    check(a.dtype == np.float32, f"{path}: dtype {a.dtype}, expected float32")
    if shape is not None:
        check(a.shape == shape, f"{path}: shape {a.shape}, expected {shape}")
    return a


def close(a, b, tol, what):
    check(a.shape == b.shape, f"{what}: shape {a.shape} vs {b.shape}")
    d = float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64)))) if a.size else 0.0
    check(d <= tol, f"{what}: max abs difference {d:.3g} > {tol:g}")
    return d


def save(path, a):
    np.save(path, a)
    return path


# ---------------------------------------------------------------------------------------------------------
# Good paths
# ---------------------------------------------------------------------------------------------------------

@test
def help_and_version():
    out = ok("--help")
    for word in ["convert", "view", "Exit status"]:
        check(word in out, f"--help does not mention {word!r}:\n{out}")
    out = ok("convert", "--help")
    for word in ["--to", "--skeleton", "--target-skeleton", "--fps", "IN", "OUT", "bandai", "smpl22"]:
        check(word in out, f"convert --help does not mention {word!r}:\n{out}")
    out = ok("view", "--help")
    for word in ["--caption", "--skeleton", "-o"]:
        check(word in out, f"view --help does not mention {word!r}:\n{out}")
    out = ok("--version")
    check(re.fullmatch(r"flowcomotion \d+\.\d+\.\d+\n", out), f"--version printed {out!r}")


@test
def golden_features_from_golden_joints():
    d = workdir("golden_features")
    target = golden("target_skeleton.joints.npy")
    for clip in CLIPS:
        joints = load(golden(clip + ".joints.npy"))
        want = load(golden(clip + ".features.npy"))
        out = os.path.join(d, clip + ".features.npy")
        ok("convert", "--to", "features", "--target-skeleton", target, golden(clip + ".joints.npy"), out)
        got = load(out, (joints.shape[0] - 1, 263))
        close(got[:, :259], want[:, :259], TOL, clip + " continuous features")
        check(np.array_equal(got[:, 259:], want[:, 259:]), clip + ": foot contacts differ from the golden ones")
    # A target of other proportions (scale 1.069), where uniform_skeleton really rescales.
    extra = os.path.join(GOLDEN, "extra")
    out = os.path.join(d, "extra.features.npy")
    ok("convert", "--to", "features", "--target-skeleton", os.path.join(extra, "target_skeleton_yscaled.joints.npy"),
       os.path.join(extra, "dataset-1_run_normal_001.target_yscaled.joints.npy"), out)
    want = load(os.path.join(extra, "dataset-1_run_normal_001.target_yscaled.features.npy"))
    got = load(out, want.shape)
    close(got[:, :259], want[:, :259], TOL, "extra (y-scaled target) continuous features")
    check(np.array_equal(got[:, 259:], want[:, 259:]), "extra: foot contacts differ")


@test
def default_target_is_the_inputs_first_frame():
    # The golden target skeleton is frame 0 of walk-turn-left, so without --target-skeleton that clip must
    # give the golden features; another clip's default differs from its golden-target result only through
    # bone lengths (all Bandai clips share one rig: scale 1, so the difference is small but the contract is
    # "own first frame", which the first check pins).
    d = workdir("default_target")
    clip = CLIPS[0]
    out = os.path.join(d, "f.npy")
    ok("convert", "--to", "features", golden(clip + ".joints.npy"), out)
    want = load(golden(clip + ".features.npy"))
    got = load(out, want.shape)
    close(got[:, :259], want[:, :259], TOL, "default target, " + clip)
    # With a different input, the default target must be THAT input's frame 0: pass it explicitly and compare.
    joints = load(golden(CLIPS[2] + ".joints.npy"))
    first = save(os.path.join(d, "first.npy"), np.ascontiguousarray(joints[0]))
    a, b = os.path.join(d, "a.npy"), os.path.join(d, "b.npy")
    ok("convert", "--to", "features", golden(CLIPS[2] + ".joints.npy"), a)
    ok("convert", "--to", "features", "--target-skeleton", first, golden(CLIPS[2] + ".joints.npy"), b)
    check(np.array_equal(np.load(a), np.load(b)), "default target differs from an explicit frame-0 target")


@test
def joints_from_features_and_identity():
    d = workdir("joints")
    for clip in CLIPS:
        want = load(golden(clip + ".recovered_joints.npy"))
        out = os.path.join(d, clip + ".joints.npy")
        ok("convert", "--to", "joints", golden(clip + ".features.npy"), out)
        close(load(out, want.shape), want, TOL, clip + " joints recovered from features")
    # Joints in, joints out: exactly the input (float32 round trip), as is features -> features.
    src = golden(CLIPS[1] + ".joints.npy")
    out = os.path.join(d, "same.npy")
    ok("convert", "--to", "joints", src, out)
    check(np.array_equal(load(out), np.load(src)), "joints -> joints changed the values")
    src = golden(CLIPS[1] + ".features.npy")
    ok("convert", "--to", "features", src, out)
    check(np.array_equal(load(out), np.load(src)), "features -> features changed the values")
    # float64 input is accepted and written as float32.
    f64 = save(os.path.join(d, "f64.npy"), np.load(golden(CLIPS[3] + ".joints.npy")).astype(np.float64))
    ok("convert", "--to", "joints", f64, out)
    check(np.array_equal(load(out), np.load(golden(CLIPS[3] + ".joints.npy"))), "float64 joints not kept")


@test
def fps_resampling_of_npy_joints():
    d = workdir("fps")
    j = np.load(golden(CLIPS[1] + ".joints.npy"))  # (125, 22, 3)
    src = save(os.path.join(d, "j.npy"), j)
    out = os.path.join(d, "out.npy")
    # At 40 fps every second frame is an output frame: floor((125 - 1) * 20 / 40) + 1 = 63 frames.
    ok("convert", "--to", "joints", "--fps", "40", src, out)
    check(np.array_equal(load(out, (63, 22, 3)), j[::2]), "--fps 40 is not every second frame")
    # At 30 fps (the Bandai rate): output k at source 1.5k, odd k the mean of two frames;
    # floor(124 * 2 / 3) + 1 = 83 frames.
    ok("convert", "--to", "joints", "--fps", "30", src, out)
    got = load(out, (83, 22, 3))
    want = np.stack([j[3 * k // 2] if k % 2 == 0 else 0.5 * (j[(3 * k - 1) // 2] + j[(3 * k + 1) // 2])
                     for k in range(83)]).astype(np.float32)
    close(got, want, 1e-6, "--fps 30 resampling")
    # 20 fps changes nothing; 10 fps doubles (linear interpolation halfway).
    ok("convert", "--to", "joints", "--fps", "20", src, out)
    check(np.array_equal(load(out), j), "--fps 20 changed the joints")
    ok("convert", "--to", "joints", "--fps", "10", src, out)
    got = load(out, (249, 22, 3))
    close(got[::2], j, 1e-6, "--fps 10 even frames")
    close(got[1::2], 0.5 * (j[:-1] + j[1:]), 1e-6, "--fps 10 odd frames")
    # Features are then computed from the resampled joints.
    ok("convert", "--to", "features", "--fps", "40", src, out)
    load(out, (62, 263))


@test
def bvh_import_matches_golden_joints():
    d = workdir("bvh_import")
    for clip in CLIPS:
        out = os.path.join(d, clip + ".npy")
        ok("convert", "--to", "joints", "--skeleton", "bandai", bvh(clip), out)
        want = load(golden(clip + ".joints.npy"))
        close(load(out, want.shape), want, TOL, clip + " BVH import vs golden joints")
    # The whole chain, BVH -> features, against the golden features.
    clip = CLIPS[0]
    out = os.path.join(d, "features.npy")
    ok("convert", "--to", "features", "--skeleton", "bandai", "--target-skeleton",
       golden("target_skeleton.joints.npy"), bvh(clip), out)
    want = load(golden(clip + ".features.npy"))
    got = load(out, want.shape)
    close(got[:, :259], want[:, :259], TOL, "BVH -> features")
    check(np.array_equal(got[:, 259:], want[:, 259:]), "BVH -> features: contacts differ")


@test
def bvh_fps_override():
    # Bandai files are 30 fps. Saying 30 changes nothing; saying 60 makes output frame m source frame 3m,
    # which is frame 2m of the 30 fps import (source frame 1.5 * 2m): no interpolation in either.
    d = workdir("bvh_fps")
    clip = CLIPS[1]
    base, f30, f60 = (os.path.join(d, n) for n in ("base.npy", "f30.npy", "f60.npy"))
    ok("convert", "--to", "joints", "--skeleton", "bandai", bvh(clip), base)
    ok("convert", "--to", "joints", "--skeleton", "bandai", "--fps", "30", bvh(clip), f30)
    ok("convert", "--to", "joints", "--skeleton", "bandai", "--fps", "60", bvh(clip), f60)
    b, a30, a60 = np.load(base), np.load(f30), np.load(f60)
    check(np.array_equal(a30, b), "--fps 30 on a 30 fps BVH changed the import")
    frames = 187  # the clip's BVH frame count (golden README)
    check(a60.shape == ((frames - 1) * 20 // 60 + 1, 22, 3), f"--fps 60 gave shape {a60.shape}")
    close(a60, b[::2][: a60.shape[0]], 1e-5, "--fps 60 vs every second frame of the 30 fps import")


@test
def cmu_import_is_a_plausible_body():
    d = workdir("cmu")
    src = os.path.join(DATA, "cmu", "bvh", "01_01.bvh")
    out = os.path.join(d, "cmu.npy")
    ok("convert", "--to", "joints", "--skeleton", "cmu", src, out)
    j = load(out)
    check(j.ndim == 3 and j.shape[1:] == (22, 3) and j.shape[0] > 10, f"CMU import shape {j.shape}")
    # 120 fps source resampled to 20: about a sixth of the frames.
    with open(src) as f:
        n = int(re.search(r"Frames:\s*(\d+)", f.read()).group(1))
    check(abs(j.shape[0] - ((n - 1) // 6 + 1)) <= 1, f"CMU import has {j.shape[0]} frames for {n} at 120 fps")
    height = j[:, 15, 1] - j[:, [10, 11], 1].min(axis=1)  # head above the lower foot, metres
    check(1.2 < float(np.median(height)) < 2.0, f"CMU head height above the feet {np.median(height):.2f} m")
    left = j[0, 16] - j[0, 17]  # left shoulder - right shoulder; facing from hips+shoulders
    check(np.linalg.norm(left) > 0.1, "CMU shoulders collapsed")


def bone_lengths(j):
    parents = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19]
    return np.stack([np.linalg.norm(j[:, i] - j[:, parents[i]], axis=1) for i in range(1, 22)], axis=1)


@test
def bvh_export_round_trip():
    # The exporter writes a skeleton (median bone lengths) and rotations: a rigid motion comes back exactly,
    # a motion whose bones vary comes back with every bone at its median length.
    d = workdir("bvh_export")
    clip = CLIPS[0]
    out_bvh, back = os.path.join(d, "out.bvh"), os.path.join(d, "back.npy")
    # Rigid: the BVH's own frames, unresampled (--fps 20 makes its Frame Time 1/20 s).
    rigid = os.path.join(d, "rigid.npy")
    ok("convert", "--to", "joints", "--skeleton", "bandai", "--fps", "20", bvh(clip), rigid)
    ok("convert", "--to", "bvh", rigid, out_bvh)
    text = open(out_bvh).read()
    check(text.startswith("HIERARCHY"), "exported BVH does not start with HIERARCHY")
    m = re.search(r"Frames:\s*(\d+)\s*\nFrame Time:\s*([0-9.eE+-]+)", text)
    check(m is not None, "exported BVH has no Frames / Frame Time")
    check(int(m.group(1)) == 102, f"exported BVH has {m.group(1)} frames, expected the clip's 102")
    check(abs(float(m.group(2)) - 0.05) < 1e-9, f"exported BVH Frame Time {m.group(2)}, expected 0.05 (20 fps)")
    ok("convert", "--to", "joints", "--skeleton", "smpl22", out_bvh, back)
    close(load(back, (102, 22, 3)), np.load(rigid), TOL, "rigid joints -> BVH -> joints")
    # Recovered joints have the target skeleton's bones in every frame: rigid too.
    ok("convert", "--to", "bvh", golden(clip + ".features.npy"), out_bvh)
    ok("convert", "--to", "joints", "--skeleton", "smpl22", out_bvh, back)
    close(load(back, (67, 22, 3)), np.load(golden(clip + ".recovered_joints.npy")), TOL, "features -> BVH -> joints")
    # The golden joints were resampled 30 -> 20 fps, which shortens bones by up to 3.4 mm.
    src = np.load(golden(clip + ".joints.npy"))
    for args in [("convert", "--to", "bvh", golden(clip + ".joints.npy"), out_bvh),
                 ("convert", "--to", "bvh", "--skeleton", "bandai", bvh(clip), out_bvh)]:
        ok(*args)
        ok("convert", "--to", "joints", "--skeleton", "smpl22", out_bvh, back)
        got = load(back, (68, 22, 3))
        close(got, src, 5e-3, f"{args[-2]} -> BVH -> joints (non-rigid input)")
        lengths = bone_lengths(got.astype(np.float64))
        check(float(lengths.std(axis=0).max()) < 1e-5, "exported bones change length over time")
        close(lengths[0], np.median(bone_lengths(src.astype(np.float64)), axis=0), 1e-5, "exported bone lengths vs median")


@test
def view_writes_a_self_contained_page():
    d = workdir("view")
    caption = 'a person walks & turns left <script>alert("x")</script>'
    sources = [(golden(CLIPS[0] + ".joints.npy"), []), (golden(CLIPS[0] + ".features.npy"), []),
               (bvh(CLIPS[0]), ["--skeleton", "bandai"])]
    for i, (src, extra) in enumerate(sources):
        out = os.path.join(d, f"v{i}.html")
        ok("view", src, *extra, "--caption", caption, "-o", out)
        html = open(out, encoding="utf-8").read()
        check(html.startswith("<!DOCTYPE html>"), f"{out}: not an HTML document")
        for bad in ["http:", "https:", "src=", "href=", "<link", "@import", "url(", "//cdn"]:
            check(bad not in html, f"{out}: has an external reference ({bad!r})")
        check("<script>alert" not in html, f"{out}: the caption was not escaped")
        check("a person walks &amp; turns left &lt;script&gt;" in html, f"{out}: the escaped caption is missing")
        check(html.count("<script>") == 1, f"{out}: expected exactly one (inline) script")
        check(re.search(r'"frames":(\d+)', html), f"{out}: no frame count in the embedded data")
    frames = [int(re.search(r'"frames":(\d+)', open(os.path.join(d, f"v{i}.html")).read()).group(1)) for i in range(3)]
    check(frames == [68, 67, 68], f"viewer frame counts {frames}, expected [68, 67, 68]")


@test
def success_replaces_an_existing_output():
    d = workdir("replace")
    out = os.path.join(d, "out.npy")
    with open(out, "w") as f:
        f.write("old contents")
    ok("convert", "--to", "joints", golden(CLIPS[3] + ".joints.npy"), out)
    check(np.array_equal(np.load(out), np.load(golden(CLIPS[3] + ".joints.npy"))), "OUT was not replaced")
    check(sorted(os.listdir(d)) == ["out.npy"], f"files left behind: {os.listdir(d)}")


# ---------------------------------------------------------------------------------------------------------
# Bad paths
# ---------------------------------------------------------------------------------------------------------

def write_text(path, text):
    with open(path, "w") as f:
        f.write(text)
    return path


def expect_failure(name, args, code, pattern, out=None, preexisting=False):
    """Runs a failing command; checks exit code, one stderr line matching `pattern`, nothing written."""
    rc, stdout, stderr = run(*args)
    where = f"[{name}] `flowcomotion {' '.join(map(str, args))}`"
    check(rc == code, f"{where}: exit status {rc}, expected {code}; stderr: {stderr.strip()!r}")
    check(stderr.endswith("\n") and stderr.count("\n") == 1, f"{where}: stderr is not exactly one line: {stderr!r}")
    check(stderr.startswith("flowcomotion: error: "), f"{where}: stderr does not start with the tool's prefix: {stderr!r}")
    check(re.search(pattern, stderr), f"{where}: stderr {stderr.strip()!r} does not match {pattern!r}")
    check(stdout == "", f"{where}: stdout is not empty: {stdout!r}")
    if out is not None:
        directory = os.path.dirname(out)
        if preexisting:
            check(open(out, "rb").read() == b"previous contents\n", f"{where}: an existing OUT was modified")
        elif os.path.isdir(directory):
            check(not os.path.exists(out), f"{where}: OUT {out} was created")
        if os.path.isdir(directory):
            leftovers = [f for f in os.listdir(directory) if ".tmp." in f]
            check(not leftovers, f"{where}: temporary files left: {leftovers}")


@test
def bad_inputs():
    d = workdir("bad_inputs")
    inputs = workdir("bad_inputs_src")
    g = np.load(golden(CLIPS[3] + ".joints.npy"))
    feat = np.load(golden(CLIPS[3] + ".features.npy"))
    good_bvh = open(bvh(CLIPS[3])).read()
    head, motion = good_bvh.split("MOTION", 1)
    lines = motion.strip("\n").split("\n")
    nan_joints = g.copy()
    nan_joints[3, 4, 1] = np.nan
    inf_features = feat.copy()
    inf_features[2, 100] = np.inf
    fortran = np.asfortranarray(np.random.default_rng(0).standard_normal((4, 263)).astype(np.float32))
    truncated_npy = open(golden(CLIPS[3] + ".joints.npy"), "rb").read()[:-10]
    cases = [
        # (name, input file, extra args, exit code, stderr pattern)
        ("shape (5, 7)", save(os.path.join(inputs, "a57.npy"), np.zeros((5, 7), np.float32)), [], 1,
         r"a57\.npy: expected shape \(T, 263\) or \(T, 22, 3\), got \(5, 7\)"),
        ("shape (5, 22, 2)", save(os.path.join(inputs, "a5222.npy"), np.zeros((5, 22, 2), np.float32)), [], 1,
         r"got \(5, 22, 2\)"),
        ("1-d", save(os.path.join(inputs, "a1d.npy"), np.zeros(263, np.float32)), [], 1, r"got \(263,\)"),
        ("4-d", save(os.path.join(inputs, "a4d.npy"), np.zeros((2, 22, 3, 1), np.float32)), [], 1,
         r"got \(2, 22, 3, 1\)"),
        ("no frames", save(os.path.join(inputs, "a0.npy"), np.zeros((0, 263), np.float32)), [], 1, r"no frames"),
        ("NaN joints", save(os.path.join(inputs, "nan.npy"), nan_joints), [], 1, r"nan\.npy.*(nan|NaN)"),
        ("inf features", save(os.path.join(inputs, "inf.npy"), inf_features), [], 1, r"inf\.npy.*inf"),
        ("fortran order", save(os.path.join(inputs, "fortran.npy"), fortran), [], 1, r"fortran"),
        ("not an npy", write_text(os.path.join(inputs, "text.npy"), "hello\n"), [], 1, r"text\.npy"),
        ("truncated npy", os.path.join(inputs, "trunc.npy"), [], 1, r"trunc\.npy"),
        ("missing file", os.path.join(inputs, "missing.npy"), [], 1, r"missing\.npy"),
        ("IN is a directory", os.path.join(inputs, "dir.npy"), [], 1, r"dir\.npy"),
        ("missing bvh", os.path.join(inputs, "missing.bvh"), ["--skeleton", "bandai"], 1, r"missing\.bvh"),
        ("garbage BVH", write_text(os.path.join(inputs, "garbage.bvh"), "this is not a bvh file\n"),
         ["--skeleton", "bandai"], 1, r"garbage\.bvh"),
        ("empty BVH", write_text(os.path.join(inputs, "empty.bvh"), ""), ["--skeleton", "bandai"], 1, r"empty\.bvh"),
        ("truncated BVH", write_text(os.path.join(inputs, "trunc.bvh"), good_bvh[: len(good_bvh) // 2]),
         ["--skeleton", "bandai"], 1, r"trunc\.bvh"),
        ("BVH header only", write_text(os.path.join(inputs, "header.bvh"), head), ["--skeleton", "bandai"], 1,
         r"header\.bvh"),
        ("BVH short motion line",
         write_text(os.path.join(inputs, "short.bvh"), head + "MOTION\n" + "\n".join(lines[:3] + [lines[3].rsplit(" ", 5)[0]] + lines[4:]) + "\n"),
         ["--skeleton", "bandai"], 1, r"short\.bvh"),
        ("BVH non-number", write_text(os.path.join(inputs, "word.bvh"), head + "MOTION\n" + "\n".join(
            lines[:4] + [lines[4].replace(lines[4].split()[7], "abc", 1)] + lines[5:]) + "\n"),
         ["--skeleton", "bandai"], 1, r"word\.bvh"),
        ("BVH NaN", write_text(os.path.join(inputs, "nan.bvh"), head + "MOTION\n" + "\n".join(
            lines[:4] + [lines[4].replace(lines[4].split()[7], "nan", 1)] + lines[5:]) + "\n"),
         ["--skeleton", "bandai"], 1, r"nan\.bvh"),
        ("BVH wrong preset", bvh(CLIPS[3]), ["--skeleton", "cmu"], 1, r"\.bvh"),
        ("all-zero joints (undefined features)", save(os.path.join(inputs, "zeros.npy"), np.zeros((4, 22, 3), np.float32)),
         [], 1, r"not finite|undefined|zero"),
    ]
    os.makedirs(os.path.join(inputs, "dir.npy"), exist_ok=True)
    with open(os.path.join(inputs, "trunc.npy"), "wb") as f:
        f.write(truncated_npy)
    for name, src, extra, code, pattern in cases:
        to = "features"
        out = os.path.join(d, "out.npy")
        expect_failure(name, ["convert", "--to", to, *extra, src, out], code, pattern, out)
        # The same input through the viewer: nothing but the error (the all-zero case draws fine there).
        if name.startswith("all-zero"):
            continue
        html = os.path.join(d, "out.html")
        expect_failure(name + " (view)", ["view", src, *extra, "-o", html], code, pattern, html)
    # An existing OUT is left exactly as it was.
    out = write_text(os.path.join(d, "keep.npy"), "previous contents\n")
    expect_failure("existing OUT kept", ["convert", "--to", "joints", cases[0][1], out], 1, r"got \(5, 7\)", out,
                   preexisting=True)
    out = write_text(os.path.join(d, "keep.bvh"), "previous contents\n")
    expect_failure("existing BVH OUT kept", ["convert", "--to", "bvh", os.path.join(inputs, "nan.npy"), out], 1,
                   r"nan", out, preexisting=True)
    # One frame of joints has no features (they need two).
    one = save(os.path.join(inputs, "one.npy"), g[:1])
    expect_failure("one frame", ["convert", "--to", "features", one, os.path.join(d, "o.npy")], 1, r"at least 2 frames",
                   os.path.join(d, "o.npy"))
    # A bad target skeleton.
    src = golden(CLIPS[3] + ".joints.npy")
    out = os.path.join(d, "t.npy")
    for tname, tfile, pattern in [
        ("target shape", save(os.path.join(inputs, "t21.npy"), np.zeros((21, 3), np.float32)), r"\(22, 3\).*\(21, 3\)"),
        ("target NaN", save(os.path.join(inputs, "tnan.npy"), np.full((22, 3), np.nan, np.float32)), r"tnan\.npy"),
        ("target missing", os.path.join(inputs, "tmissing.npy"), r"tmissing\.npy"),
    ]:
        expect_failure(tname, ["convert", "--to", "features", "--target-skeleton", tfile, src, out], 1, pattern, out)


@test
def unwritable_outputs():
    src = golden(CLIPS[3] + ".joints.npy")
    d = workdir("unwritable")
    os.makedirs(os.path.join(d, "a_directory.npy"), exist_ok=True)
    os.makedirs(os.path.join(d, "a_directory.html"), exist_ok=True)
    cases = [
        ("no such directory", os.path.join(d, "nope", "out.npy"), r"nope"),
        ("OUT is a directory", os.path.join(d, "a_directory.npy"), r"a_directory\.npy"),
    ]
    if os.geteuid() == 0:
        # root ignores permission bits; /proc refuses new files whoever asks.
        cases.append(("unwritable directory", "/proc/flowcomotion-test.npy", r"flowcomotion-test\.npy"))
    else:
        ro = workdir("read_only")
        os.chmod(ro, 0o555)
        cases.append(("unwritable directory", os.path.join(ro, "out.npy"), r"out\.npy"))
    for name, out, pattern in cases:
        expect_failure(name, ["convert", "--to", "joints", src, out], 1, pattern,
                       None if name == "OUT is a directory" else out)
        html = out[: -len(".npy")] + ".html"
        expect_failure(name + " (view)", ["view", src, "-o", html], 1, pattern.replace(r"\.npy", r"\.html"),
                       None if name == "OUT is a directory" else html)
        check(sorted(os.listdir(d)) == ["a_directory.html", "a_directory.npy"], f"[{name}] files left: {os.listdir(d)}")
        check(not os.listdir(os.path.join(d, "a_directory.npy")), f"[{name}] a file was written into the directory OUT")


@test
def bad_usage():
    d = workdir("usage")
    src = golden(CLIPS[3] + ".joints.npy")
    feats = golden(CLIPS[3] + ".features.npy")
    out = os.path.join(d, "out.npy")
    txt = write_text(os.path.join(d, "in.txt"), "1 2 3\n")
    cases = [
        ("no subcommand", [], r"subcommand"),
        ("unknown subcommand", ["frobnicate"], r"frobnicate"),
        ("missing --to", ["convert", src, out], r"--to"),
        ("bad --to", ["convert", "--to", "mp4", src, out], r"mp4"),
        ("missing OUT", ["convert", "--to", "joints", src], r"OUT"),
        ("missing IN and OUT", ["convert", "--to", "joints"], r"IN"),
        ("unknown option", ["convert", "--to", "joints", "--frobnicate", src, out], r"frobnicate"),
        ("unknown skeleton", ["convert", "--to", "joints", "--skeleton", "mixamo", bvh(CLIPS[3]), out], r"mixamo"),
        ("BVH without --skeleton", ["convert", "--to", "joints", bvh(CLIPS[3]), out], r"--skeleton"),
        ("--skeleton with npy", ["convert", "--to", "joints", "--skeleton", "bandai", src, out], r"--skeleton"),
        ("unknown input type", ["convert", "--to", "joints", txt, out], r"in\.txt.*\.bvh or \.npy"),
        ("wrong OUT extension", ["convert", "--to", "joints", src, os.path.join(d, "out.bvh")], r"\.npy"),
        ("wrong OUT extension bvh", ["convert", "--to", "bvh", src, os.path.join(d, "out.npy")], r"\.bvh"),
        ("--fps 0", ["convert", "--to", "joints", "--fps", "0", src, out], r"--fps|frame rate"),
        ("--fps negative", ["convert", "--to", "joints", "--fps", "-20", src, out], r"--fps|frame rate|-20"),
        ("--fps nan", ["convert", "--to", "joints", "--fps", "nan", src, out], r"frame rate|nan"),
        ("--fps inf", ["convert", "--to", "joints", "--fps", "inf", src, out], r"frame rate|inf"),
        ("--fps word", ["convert", "--to", "joints", "--fps", "fast", src, out], r"fast"),
        ("--fps with features", ["convert", "--to", "joints", "--fps", "30", feats, out], r"--fps.*features"),
        ("--target-skeleton with --to joints",
         ["convert", "--to", "joints", "--target-skeleton", golden("target_skeleton.joints.npy"), src, out],
         r"--target-skeleton"),
        ("--target-skeleton with features input",
         ["convert", "--to", "features", "--target-skeleton", golden("target_skeleton.joints.npy"), feats, out],
         r"--target-skeleton"),
        ("view without -o", ["view", src], r"-o|--output"),
        ("view to non-html", ["view", src, "-o", out], r"\.html"),
        ("view unknown skeleton", ["view", bvh(CLIPS[3]), "--skeleton", "x", "-o", os.path.join(d, "v.html")], r"x"),
        ("view BVH without --skeleton", ["view", bvh(CLIPS[3]), "-o", os.path.join(d, "v.html")], r"--skeleton"),
    ]
    for name, args, pattern in cases:
        expect_failure(name, args, 2, pattern, out)
        check(sorted(os.listdir(d)) == ["in.txt"], f"[{name}] files left: {os.listdir(d)}")


def main():
    global ARGS, DATA, GOLDEN, SCRATCH
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--binary", required=True)
    ap.add_argument("--data-dir", default="")
    ap.add_argument("--golden-dir", default="")
    ap.add_argument("-k", default="", help="run only the tests whose name contains this")
    ARGS = ap.parse_args()
    DATA = os.environ.get("FCM_DATA_DIR") or ARGS.data_dir
    golden_root = os.environ.get("FCM_GOLDEN_DIR") or ARGS.golden_dir
    for what, path, env in [("data", DATA, "FCM_DATA_DIR"), ("golden", golden_root, "FCM_GOLDEN_DIR")]:
        if not path or not os.path.isdir(path):
            print(f"FAIL: {what} directory {path!r} not found: set {env} or configure with -D{env}=DIR", file=sys.stderr)
            return 1
    GOLDEN = os.path.join(golden_root, "humanml3d")
    if not os.access(ARGS.binary, os.X_OK):
        print(f"FAIL: {ARGS.binary} is not an executable", file=sys.stderr)
        return 1
    SCRATCH = tempfile.mkdtemp(prefix="fcm-cli-test-")
    failures = 0
    selected = [t for t in TESTS if ARGS.k in t.__name__]
    try:
        for t in selected:
            try:
                t()
                print(f"ok    {t.__name__}")
            except Failure as e:
                failures += 1
                print(f"FAIL  {t.__name__}: {e}")
            except Exception:
                failures += 1
                print(f"ERROR {t.__name__}:\n{traceback.format_exc()}")
    finally:
        for root, dirs, _ in os.walk(SCRATCH):
            for x in dirs:
                os.chmod(os.path.join(root, x), 0o755)
        shutil.rmtree(SCRATCH, ignore_errors=True)
    print(f"{len(selected) - failures} of {len(selected)} CLI tests passed")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
