"""The README's main job, `scripts/demo.sh "prompt"`, run as a new user would: on a copy of the project's
files (so that it builds its own build/ directory, not the one these tests run from). It must write a BVH of
the prompt's motion (the bundled model's SMPL-22 skeleton, 120 frames at 20 fps) and an HTML viewer, and say
how long each phase took. The tool it builds is the generate-only one (FCM_TOOL_GENERATE_ONLY): generate,
convert and view work, another command is one clear line naming the build option, and that option with the
tests turned on stops at configure time with a message. Run by ctest:
    /usr/bin/python3 tests/cli/demo_test.py --source .
"""
import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile

ap = argparse.ArgumentParser()
ap.add_argument("--source", required=True, help="the project's source directory")
args = ap.parse_args()
source = os.path.abspath(args.source)

failures = []


def check(ok, what):
    if not ok:
        failures.append(what)


def project_files(src):
    """The files a clone has: git's list when there is a repository, else everything but build trees."""
    p = subprocess.run(["git", "-C", src, "ls-files", "-z"], capture_output=True)
    if p.returncode == 0 and p.stdout:
        return [f for f in p.stdout.decode().split("\0") if f]
    out = []
    for root, dirs, files in os.walk(src):
        dirs[:] = [d for d in dirs if not d.startswith("build") and d not in (".git", "runs")]
        out += [os.path.relpath(os.path.join(root, f), src) for f in files]
    return out


with tempfile.TemporaryDirectory(prefix="fcm-demo-") as tmp:
    copy = os.path.join(tmp, "fcm")
    for rel in project_files(source):
        if not os.path.isfile(os.path.join(source, rel)):
            continue  # a tracked file deleted in the working tree
        os.makedirs(os.path.dirname(os.path.join(copy, rel)), exist_ok=True)
        shutil.copy2(os.path.join(source, rel), os.path.join(copy, rel))
    work = os.path.join(tmp, "work")
    os.makedirs(work)

    env = dict(os.environ)
    env.pop("FCM_GENERATE_ARGS", None)
    p = subprocess.run(["bash", os.path.join(copy, "scripts", "demo.sh"), "a person walks forward, then turns left"],
                       cwd=work, capture_output=True, text=True, env=env)
    check(p.returncode == 0, f"demo.sh exited {p.returncode}:\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}")
    phases = re.search(r"demo: packages (\d+) s, build (\d+) s, generate (\d+) s", p.stdout)
    check(phases is not None, "demo.sh did not print its phase times:\n" + p.stdout[-1000:])
    if phases:
        print("demo phases (s): packages %s, build %s, generate %s" % phases.groups())

    bvh = os.path.join(work, "motion.bvh")
    html = os.path.join(work, "motion.html")
    if os.path.isfile(bvh):
        text = open(bvh).read()
        check(text.startswith("HIERARCHY"), "motion.bvh does not start with HIERARCHY")
        check(text.count("JOINT ") == 21, f"motion.bvh has {text.count('JOINT ')} JOINTs, the SMPL-22 skeleton 21")
        frames = re.search(r"Frames:\s*(\d+)", text)
        check(frames is not None and int(frames.group(1)) == 120,
              f"motion.bvh has {frames.group(1) if frames else 'no'} frames, expected 120 (6 s at 20 fps)")
        check(re.search(r"Frame Time:\s*0\.05\b", text) is not None, "motion.bvh is not at 20 fps (Frame Time 0.05)")
    else:
        failures.append("demo.sh wrote no motion.bvh")
    check(os.path.isfile(html) and os.path.getsize(html) > 10000 and "a person walks forward" in open(html).read(),
          "demo.sh wrote no motion.html captioned with the prompt")

    tool = os.path.join(copy, "build", "examples", "flowcomotion")
    if os.path.isfile(tool):
        q = subprocess.run([tool, "train", "--stage", "1"], capture_output=True, text=True)
        check(q.returncode == 2 and "FCM_TOOL_GENERATE_ONLY" in q.stderr and q.stderr.count("\n") == 1,
              f"the generate-only tool's 'train': exit {q.returncode}, stderr {q.stderr!r}")
        # convert and view are in it: the generated BVH back to joints, then a viewer of them.
        joints = os.path.join(work, "walk.joints.npy")
        q = subprocess.run([tool, "convert", "--to", "joints", "--skeleton", "smpl22", bvh, joints],
                           capture_output=True, text=True)
        check(q.returncode == 0 and os.path.isfile(joints), f"convert in the generate-only tool: {q.stderr!r}")
        q = subprocess.run([tool, "view", joints, "-o", os.path.join(work, "walk.html")], capture_output=True, text=True)
        check(q.returncode == 0, f"view in the generate-only tool: {q.stderr!r}")
    else:
        failures.append("demo.sh left no build/examples/flowcomotion")

    # The option with the tests on: a configure-time error naming both, before anything is built.
    q = subprocess.run(["cmake", "-S", copy, "-B", os.path.join(tmp, "both"), "-G", "Ninja",
                        "-DFCM_TOOL_GENERATE_ONLY=ON", "-DFCM_BUILD_TESTS=ON", "-DFCM_BUILD_BENCHMARKS=OFF"],
                       capture_output=True, text=True)
    check(q.returncode != 0 and "FCM_TOOL_GENERATE_ONLY=ON builds flowcomotion without the commands" in q.stderr,
          f"configure with FCM_TOOL_GENERATE_ONLY=ON and FCM_BUILD_TESTS=ON: exit {q.returncode}\n{q.stderr[-1500:]}")

for f in failures:
    print("FAIL:", f)
if failures:
    sys.exit(1)
print("OK: scripts/demo.sh wrote motion.bvh (SMPL-22, 120 frames) and motion.html; the generate-only tool "
      "converts, views and names the commands it leaves out")
