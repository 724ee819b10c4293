"""`flowcomotion generate --prefix FILE`: continuing a real Bandai-Namco clip with the bundled model
(docs/control.md). Asserted, for the clip's own BVH and three prompts x three seeds:
  - the output starts with the clip's frames exactly (float32 bits of `convert --to joints` of the same file);
  - it has the clip's frames plus the asked new ones, in every format;
  - the seam is continuous: the velocity change at the first new frame (max over joints and axes) is at most
    1.5x the clip's own largest frame-to-frame velocity change (measured on 2026-12-22: at most 1.3x);
  - the new part does what the prompt says: "turns left" turns the body's facing by more than +45 degrees,
    "turns right" by less than -45, "walks forward" stays within 30 (prompt checks' convention: eval/prompts.hpp);
Long motions (--segment TEXT SECONDS ...): 60 s of walking in six segments keeps its root height (per 10 s
within 3 cm) and its ground (within 3 cm of 0, its six values within 2 cm of each other), every join's velocity change is within the largest inside
the pieces, and "walks forward" 5 s then "walks backward" 5 s goes > 1 m forward, then > 1 m backward.
Keyframes (--keyframe FILE#FRAME@SECONDS ...): three frames of a real walk at 0, 3 and 6 s of an 8 s motion
are its frames 0, 60 and 120 bit for bit, in every format, and the velocity change next to each is within
2x the clip's own largest (measured 2026-12-22: up to 1.3x).
Editing (--edit FILE --edit-joints upper --edit-range 2:4.5 --text "a person waves both hands"): the real walk's
frames outside 2-4.5 s and its lower body inside are kept bit for bit, its bone lengths everywhere, and both
wrists are raised in the edited frames, above where the walk has them.
Feet: generated walking (seeds 0-2) slides less after the clean-up than the decoder's joints, and within 1.5x
of the real walks (eval::foot_skating_ratio's definition); generated bowing stays at <= 0.05.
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
        # measured on 2026-12-22: root 0.847-0.862 m; the ground 0-6 mm as decoded, 11-22 mm after the foot
        # clean-up (no foot below the floor any more, swings lifted); it sank 3.5 cm when each piece was put on
        # the lowest point of what it continued. No drift: within 3 cm of 0 and of each other by 2 cm.
        if max(abs(r - root[0]) for r in root) > 0.03 or max(abs(g) for g in ground) > 0.03 or np.ptp(ground) > 0.02:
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

    # Keyframes: frames 0, 60 and 120 of the real walk at 0, 3 and 6 s.
    walk = os.path.join(CLIPS, "dataset-1_walk_normal_001.bvh")
    wj = np.load(os.path.join(tmp, "dataset-1_walk_normal_001.joints.npy"))
    clip_accel = max(max_accel(wj.astype(np.float64), t) for t in range(2, len(wj)))
    for seed in range(2):
        o = os.path.join(tmp, f"key{seed}")
        run("generate", "--quiet", "--text", "a person walks forward", "--seconds", "8", "--seed", str(seed),
            "--keyframe", f"{walk}#0@0", "--keyframe", f"{walk}#60@3", "--keyframe", f"{walk}#120@6",
            "--skeleton", "bandai", "--out", o + ".npy", "--out", o + ".bvh")
        if not os.path.exists(o + ".npy"):
            failures.append(f"keyframes seed {seed}: no output")
            continue
        k = np.load(o + ".npy")
        if k.shape != (160, 22, 3):
            failures.append(f"keyframes seed {seed}: shape {k.shape}, expected (160, 22, 3)")
            continue
        for at, src in ((0, 0), (60, 60), (120, 120)):
            if not np.array_equal(k[at], wj[src]):
                failures.append(f"keyframes seed {seed}: frame {at} is not the walk's frame {src} bit for bit")
        k64 = k.astype(np.float64)
        near = max(max_accel(k64, t) for t in (2, 59, 60, 61, 62, 119, 120, 121, 122))
        if near > 2.0 * clip_accel:
            failures.append(f"keyframes seed {seed}: velocity change next to a key {near:.3f} m/frame^2 is more than 2x "
                            f"the clip's own largest ({clip_accel:.3f})")
        with open(o + ".bvh") as f:
            frames = re.search(r"Frames:\s*(\d+)", f.read())
        if not frames or int(frames.group(1)) != 160:
            failures.append(f"keyframes seed {seed}: the BVH has {frames.group(1) if frames else 'no'} frames")

    # Editing the upper body of the real walk over 2-4.5 s (frames 40-89).
    bones = [(j, p) for j, p in enumerate([-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19]) if p >= 0]
    for seed in range(2):
        o = os.path.join(tmp, f"edit{seed}")
        run("generate", "--quiet", "--edit", walk, "--skeleton", "bandai", "--edit-joints", "upper", "--edit-range", "2:4.5",
            "--text", "a person waves both hands", "--seed", str(seed), "--out", o + ".npy", "--out", o + ".bvh")
        if not os.path.exists(o + ".npy"):
            failures.append(f"edit seed {seed}: no output")
            continue
        e = np.load(o + ".npy")
        if e.shape != wj.shape:
            failures.append(f"edit seed {seed}: shape {e.shape}, expected {wj.shape}")
            continue
        if not (np.array_equal(e[:40], wj[:40]) and np.array_equal(e[90:], wj[90:])):
            failures.append(f"edit seed {seed}: the frames outside 2-4.5 s are not the walk's, bit for bit")
        if not np.array_equal(e[:, [0, 1, 2, 4, 5, 7, 8, 10, 11]], wj[:, [0, 1, 2, 4, 5, 7, 8, 10, 11]]):
            failures.append(f"edit seed {seed}: the lower body is not the walk's, bit for bit")
        e64, w64 = e.astype(np.float64), wj.astype(np.float64)
        length = lambda m: np.stack([np.linalg.norm(m[:, j] - m[:, p], axis=1) for j, p in bones], axis=1)
        if np.abs(length(e64) - length(w64)).max() > 1e-4:
            failures.append(f"edit seed {seed}: bone lengths change by up to {np.abs(length(e64) - length(w64)).max():.5f} m")
        raised = (e64[50:80, [20, 21], 1] - w64[50:80, [20, 21], 1]).mean()
        if not raised > 0.1:
            failures.append(f"edit seed {seed}: the wrists are raised by {raised:+.3f} m on average in the edit (wanted > 0.1)")

    # Feet: the clean-up against the decoder's joints and the real walks (eval/metrics.hpp's definition).
    def skating(j, floor):
        f = j.reshape(len(j), 22, 3)[:, [10, 11], :].astype(np.float64)
        moved = np.linalg.norm(f[1:, :, [0, 2]] - f[:-1, :, [0, 2]], axis=2) > 0.025
        low = (f[1:, :, 1] - floor < 0.05) & (f[:-1, :, 1] - floor < 0.05)
        return float((moved & low).any(axis=1).mean())

    real = []
    for name in ("dataset-1_walk_normal_001", "dataset-1_walk_active_001", "dataset-1_walk_normal_002"):
        j = np.load(os.path.join(tmp, name + ".joints.npy")) if os.path.exists(os.path.join(tmp, name + ".joints.npy")) else None
        if j is None:
            run("convert", "--to", "joints", "--skeleton", "bandai", os.path.join(CLIPS, name + ".bvh"), os.path.join(tmp, name + ".joints.npy"))
            j = np.load(os.path.join(tmp, name + ".joints.npy"))
        real.append(skating(j, j[:, :, 1].min()))
    o = os.path.join(tmp, "feet.npy")
    measured = {}
    for text in ("a person walks forward", "a person bows"):
        for feet, flag in (("raw", ["--raw-feet"]), ("clean", [])):
            vals = []
            for seed in range(3):
                run("generate", "--quiet", "--text", text, "--seconds", "6", "--seed", str(seed), "--out", o, *flag)
                vals.append(skating(np.load(o), 0.0))
            measured[(text, feet)] = float(np.median(vals))
    walk_raw, walk_clean = measured[("a person walks forward", "raw")], measured[("a person walks forward", "clean")]
    if not (walk_clean < walk_raw and walk_clean <= 1.5 * float(np.median(real))):
        failures.append(f"feet: generated walking skates {walk_raw:.2f} as decoded, {walk_clean:.2f} cleaned; real walks "
                        f"{np.round(real, 2)} (wanted cleaned < decoded and <= 1.5x the real median)")
    if measured[("a person bows", "clean")] > 0.05:
        failures.append(f"feet: generated bowing skates {measured[('a person bows', 'clean')]:.2f} cleaned (wanted <= 0.05)")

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
        (["--skeleton", "bandai"], 2, "--skeleton applies to a .bvh --prefix, --keyframe or --edit only"),
        (["--edit", walk, "--skeleton", "bandai", "--edit-joints", "upper,tail"], 2, "unknown joint or set 'tail'"),
        (["--edit", walk, "--skeleton", "bandai", "--edit-range", "4:2"], 2, "expected START:END in seconds"),
        (["--edit", walk, "--skeleton", "bandai", "--edit-range", "1:9"], 2, "ends after"),
        (["--edit", walk, "--skeleton", "bandai", "--seconds", "3"], 2, "do not apply with --edit"),
        (["--edit-range", "1:2"], 2, "apply with --edit FILE only"),
        (["--keyframe", f"{walk}#0@0", "--keyframe", f"{walk}#0@0", "--skeleton", "bandai"], 2, "overlaps --keyframe"),
        (["--keyframe", f"{walk}#0@7", "--seconds", "6", "--skeleton", "bandai"], 2, "end after the motion's 120 frames"),
        (["--keyframe", f"{walk}#999@1", "--skeleton", "bandai"], 1, "no frame 999"),
        (["--keyframe", f"{walk}#x@1", "--skeleton", "bandai"], 2, "is not a frame number"),
        (["--keyframe", f"{walk}@soon", "--skeleton", "bandai"], 2, "is not a number of seconds"),
        (["--keyframe", f"{walk}@1", "--prefix", walk, "--skeleton", "bandai"], 2, "--keyframe and --prefix cannot be combined"),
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
      "turn as their prompts say; 60 s sequences keep their height; forward then backward reverses; keyframes are "
      "met bit for bit; edits keep what is not edited bit for bit and raise the hands; the clean-up plants generated "
      "feet within 1.5x of real walking")
