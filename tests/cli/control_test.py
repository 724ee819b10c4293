"""`flowcomotion generate --prefix FILE`: continuing a real Bandai-Namco clip with the bundled model
(docs/control.md). Asserted, for the clip's own BVH and three prompts x three seeds:
  - the output starts with the clip's frames exactly (float32 bits of `convert --to joints` of the same file);
  - it has the clip's frames plus the asked new ones, in every format;
  - the seam is continuous: the velocity change at the first new frame (max over joints and axes) is at most
    1.5x the clip's own largest frame-to-frame velocity change (measured on 2026-12-22: at most 1.3x);
  - the new part does what the prompt says: "turns left" turns the body's facing by more than +45 degrees,
    "turns right" by less than -45, "walks forward" stays within 30 (prompt checks' convention: eval/prompts.hpp);
Long motions (--segment TEXT SECONDS ...): 60 s of walking in six segments keeps its root height (per 10 s
within 3 cm) and its ground (within 2 cm of 0), every join's velocity change is within the largest inside
the pieces, and "walks forward" 5 s then "walks backward" 5 s goes > 1 m forward, then > 1 m backward.
And the error paths: a prefix too short, --features or a new part too long with --prefix, --skeleton without
it, a .bvh prefix without --skeleton, a missing file: one line, the right exit status, no output left.
Run by ctest:
    /usr/bin/python3 tests/cli/control_test.py --binary build/examples/flowcomotion --data-dir ../shared/data
"""
import argparse
import os
import re
import subprocess
import sys
import tempfile

import numpy as np

ap = argparse.ArgumentParser()
ap.add_argument("--binary", required=True)
ap.add_argument("--data-dir", required=True)
args = ap.parse_args()
CLIPS = os.path.join(args.data_dir, "bandai", "dataset-1", "data")
failures = []


def run(*cmd, want=0):
    p = subprocess.run([args.binary, *cmd], capture_output=True, text=True)
    if p.returncode != want:
        failures.append(f"{' '.join(cmd)}: exit {p.returncode}, wanted {want}\n{p.stderr[-1500:]}")
    return p


def facing_yaw(j):
    """(T, 22, 3) -> unwrapped yaw per frame: 0 facing +Z, increasing for a left turn (eval/prompts.hpp)."""
    rh, lh, rs, ls = 2, 1, 17, 16
    ax = (j[:, rh, 0] - j[:, lh, 0]) + (j[:, rs, 0] - j[:, ls, 0])
    az = (j[:, rh, 2] - j[:, lh, 2]) + (j[:, rs, 2] - j[:, ls, 2])
    return np.unwrap(np.arctan2(az, -ax))


def dominant_turn_deg(j):
    y = facing_yaw(j) - facing_yaw(j)[0]
    return float(np.degrees(y[np.argmax(np.abs(y))]))


def max_accel(j, t):
    """The largest |x(t) - 2 x(t-1) + x(t-2)| over joints and axes: the velocity change into frame t."""
    return float(np.abs(j[t] - 2 * j[t - 1] + j[t - 2]).max())


with tempfile.TemporaryDirectory(prefix="fcm-control-") as tmp:
    worst_ratio = 0.0
    for clip in ["dataset-1_walk_normal_001", "dataset-1_walk_active_001"]:
        bvh = os.path.join(CLIPS, clip + ".bvh")
        given_npy = os.path.join(tmp, clip + ".joints.npy")
        run("convert", "--to", "joints", "--skeleton", "bandai", bvh, given_npy)
        given = np.load(given_npy)
        P = len(given)
        clip_accel = max(max_accel(given.astype(np.float64), t) for t in range(2, P))
        for text, check in [("a person turns left", lambda d: d > 45), ("a person turns right", lambda d: d < -45),
                            ("a person walks forward", lambda d: abs(d) < 30)]:
            for seed in range(3):
                out = os.path.join(tmp, "c")
                run("generate", "--quiet", "--prefix", bvh, "--skeleton", "bandai", "--text", text, "--seconds", "3",
                    "--seed", str(seed), "--out", out + ".npy", "--out", out + ".bvh", "--out", out + ".html")
                what = f"{clip} + \"{text}\" seed {seed}"
                if not os.path.isfile(out + ".npy"):
                    failures.append(f"{what}: no output")
                    continue
                c = np.load(out + ".npy")
                if c.shape != (P + 60, 22, 3):
                    failures.append(f"{what}: shape {c.shape}, expected {(P + 60, 22, 3)}")
                    continue
                if not np.array_equal(c[:P], given):
                    failures.append(f"{what}: the first {P} frames are not the clip's, bit for bit "
                                    f"(max difference {np.abs(c[:P] - given).max()})")
                frames = re.search(r"Frames:\s*(\d+)", open(out + ".bvh").read())
                if not frames or int(frames.group(1)) != P + 60:
                    failures.append(f"{what}: the BVH has {frames.group(1) if frames else 'no'} frames, expected {P + 60}")
                if text not in open(out + ".html").read():
                    failures.append(f"{what}: the viewer is not captioned with the prompt")
                c64 = c.astype(np.float64)
                ratio = max_accel(c64, P) / clip_accel
                worst_ratio = max(worst_ratio, ratio)
                if ratio > 1.5:
                    failures.append(f"{what}: velocity change at the seam {max_accel(c64, P):.4f} m/frame^2 is "
                                    f"{ratio:.2f}x the clip's largest ({clip_accel:.4f})")
                turn = dominant_turn_deg(c64[P - 1:])
                if not check(turn):
                    failures.append(f"{what}: the new part turns {turn:+.0f} degrees")
    print(f"worst seam: {worst_ratio:.2f}x the clip's largest velocity change")

    # A long motion: 60 s of walking in six 10 s segments, and a forward-then-backward pair.
    def sequence(segments, seed, out):
        cmd = ["generate", "--quiet", "--seed", str(seed), "--out", out]
        for text, secs in segments:
            cmd += ["--segment", text, str(secs)]
        run(*cmd)
        return np.load(out).astype(np.float64) if os.path.isfile(out) else None

    for seed in range(2):
        j = sequence([("a person walks forward", 10)] * 6, seed, os.path.join(tmp, "long.npy"))
        if j is None or j.shape != (1200, 22, 3):
            failures.append(f"60 s sequence seed {seed}: shape {None if j is None else j.shape}, expected (1200, 22, 3)")
            continue
        root = [j[i * 200:(i + 1) * 200, 0, 1].mean() for i in range(6)]
        ground = [j[i * 200:(i + 1) * 200].min(axis=1)[:, 1].mean() for i in range(6)]
        # measured on 2026-12-22: root 0.853-0.862 m, ground within 5 mm of 0 (it sank 3.5 cm when each piece
        # was put on the lowest point of what it continued)
        if max(abs(r - root[0]) for r in root) > 0.03 or max(abs(g) for g in ground) > 0.02:
            failures.append(f"60 s sequence seed {seed}: the root height (per 10 s: {np.round(root, 3)}) or the "
                            f"ground ({np.round(ground, 3)}) drifts")
        accel = np.abs(j[2:] - 2 * j[1:-1] + j[:-2]).max(axis=(1, 2))  # accel[t - 2] is frame t's
        # where one call ends and the next begins: the first piece up to the window (196 frames), every later one
        # at most half of it, per segment (Model::generate_sequence)
        joins, done = [], 0
        for _ in range(6):
            left = 200
            while left > 0:
                n = min(left, 196 if done == 0 else 98)
                done += n
                left -= n
                if done < 1200:
                    joins.append(done)
        inside = np.delete(accel, [t - 2 for t in joins])
        if max(accel[t - 2] for t in joins) > inside.max():
            failures.append(f"60 s sequence seed {seed}: a join's velocity change {max(accel[t - 2] for t in joins):.3f} "
                            f"exceeds the largest inside the pieces ({inside.max():.3f})")
        j = sequence([("a person walks forward", 5), ("a person walks backward", 5)], seed, os.path.join(tmp, "fb.npy"))
        if j is not None:
            yaw = facing_yaw(j)
            step = np.diff(j[:, 0, :], axis=0)
            along = step[:, 0] * np.sin(yaw[:-1]) + step[:, 2] * np.cos(yaw[:-1])  # along the facing direction
            first, second = along[:99].sum(), along[120:].sum()
            if not (first > 1.0 and second < -1.0):
                failures.append(f"forward-then-backward seed {seed}: {first:+.2f} m then {second:+.2f} m along the facing")

    # Errors: one line, the exit status, nothing written.
    walk = os.path.join(CLIPS, "dataset-1_walk_normal_001.bvh")
    short = os.path.join(tmp, "short.npy")
    np.save(short, np.load(os.path.join(tmp, "dataset-1_walk_normal_001.joints.npy"))[:5])
    out = os.path.join(tmp, "err.bvh")
    cases = [
        (["--prefix", short], 1, "at least 9 are needed"),
        (["--prefix", walk, "--skeleton", "bandai", "--features", "--out", os.path.join(tmp, "f.npy")], 2,
         "--features does not apply with --prefix"),
        (["--prefix", walk, "--skeleton", "bandai", "--seconds", "60"], 2, "new frames after --prefix"),
        (["--skeleton", "bandai"], 2, "--skeleton applies to a .bvh --prefix only"),
        (["--prefix", walk], 2, "needs --skeleton"),
        (["--prefix", os.path.join(tmp, "missing.bvh"), "--skeleton", "bandai"], 1, "no such file"),
    ]
    # with --segment instead of --text
    seg_cases = [
        (["--text", "a person walks", "--segment", "a person runs", "3"], "--text and --segment exclude each other"),
        (["--segment", "a person runs", "0"], "at least one frame"),
        (["--segment", "a person runs", "3s"], "the seconds must be a number"),
        (["--segment", "a person runs", "3", "--seconds", "2"], "do not apply with --segment"),
        (["--segment", "a person runs", "3", "--prefix", walk, "--skeleton", "bandai"], "cannot be combined"),
    ]
    for extra, message in seg_cases:
        p = run("generate", "--out", out, *extra, want=2)
        if len(p.stderr.strip().splitlines()) != 1 or message not in p.stderr:
            failures.append(f"{extra}: stderr {p.stderr!r}, expected one line with {message!r}")
        if os.path.exists(out):
            failures.append(f"{extra}: an output was written")
    for extra, status, message in cases:
        p = run("generate", "--text", "a person walks", "--out", out, *extra, want=status)
        lines = p.stderr.strip().splitlines()
        if len(lines) != 1 or message not in p.stderr:
            failures.append(f"{extra}: stderr {p.stderr!r}, expected one line with {message!r}")
        if os.path.exists(out) or os.path.exists(os.path.join(tmp, "f.npy")):
            failures.append(f"{extra}: an output was written")

for f in failures:
    print("FAIL:", f)
if failures:
    sys.exit(1)
print("OK: continuations keep the clip's frames bit for bit, join it within 1.5x its own velocity changes and "
      "turn as their prompts say; 60 s sequences keep their height; forward then backward reverses")
