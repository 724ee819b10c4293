"""`flowcomotion retarget` and `generate --target`: motion on other rigs (docs/retarget.md). Asserted:
  - a Bandai clip retargeted onto its own rig comes back as the same joints (`convert --to joints` of both,
    within 0.1 mm: the six written decimals);
  - Bandai -> the CMU rig -> the Bandai rig keeps every limb bone's direction (knees, ankles, toes, elbows,
    wrists within 0.1 degree) and the pelvis path within 2 cm;
  - a rig with Mixamo names (the Bandai rig's joints renamed in its text) is recognised without a map and gets
    the same channels as the Bandai rig; --skeleton auto reads clips of such a rig (and of the CMU rig) into the
    same SMPL-22 joints as their presets; --fps sets the output's rate;
  - a rig whose feet have unknown names is refused naming the missing joint; a JSON --map that names the
    ankles fixes it; a malformed map names the file and the field;
  - generate --target writes the CMU rig's hierarchy in .bvh, and .glb that the Khronos validator passes
    (when installed), as it does convert --to gltf's and generate's own; view --rig draws several rigs side by side;
  - usage errors exit 2, bad data 1, with one line and no output left behind.
Run by ctest:
    /usr/bin/python3 tests/cli/retarget_test.py --binary build/examples/flowcomotion --data-dir ../shared/data
"""
import argparse
import json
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
WALK = os.path.join(args.data_dir, "bandai", "dataset-2", "data", "dataset-2_walk-turn-right_masculine_007.bvh")
BANDAI_RIG = os.path.join(args.data_dir, "bandai", "dataset-1", "data", "dataset-1_walk_normal_001.bvh")
CMU_RIG = os.path.join(args.data_dir, "cmu", "bvh", "01_01.bvh")
VALIDATOR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "gltf", "validate.mjs")
failures = []


def run(*cmd, want=0):
    p = subprocess.run([args.binary, *cmd], capture_output=True, text=True)
    if p.returncode != want:
        failures.append(f"{' '.join(cmd)}: exit {p.returncode}, wanted {want}\n{p.stderr[-1500:]}")
    return p


def check(ok, what):
    if not ok:
        failures.append(what)


def joints(tmp, bvh, skeleton, name):
    out = os.path.join(tmp, name + ".npy")
    run("convert", "--to", "joints", "--skeleton", skeleton, bvh, out)
    return np.load(out).astype(np.float64)


def hierarchy(path):
    with open(path) as f:
        return re.findall(r"^\s*(?:ROOT|JOINT)\s+(\S+)", f.read(), re.M)


def motion_section(path):
    with open(path) as f:
        text = f.read()
    return text[text.index("MOTION"):]


with tempfile.TemporaryDirectory() as tmp:
    t = lambda n: os.path.join(tmp, n)  # noqa: E731
    original = joints(tmp, WALK, "bandai", "original")

    # Same rig: the joints come back.
    run("retarget", "--quiet", "--skeleton", "bandai", "--target", BANDAI_RIG, WALK, t("self.bvh"))
    back = joints(tmp, t("self.bvh"), "bandai", "self")
    gap = float(np.abs(back - original).max()) if back.shape == original.shape else float("inf")
    print(f"same rig: max joint gap {gap:.2e} m")
    check(gap < 1e-4, f"Bandai -> Bandai rig: joints differ by {gap} m (shapes {back.shape} {original.shape})")

    # Onto CMU and back.
    p = run("retarget", "--skeleton", "bandai", "--target", CMU_RIG, WALK, t("cmu.bvh"))
    check("map auto: pelvis = Hips" in p.stderr and "120.000 fps" in p.stderr, "the summary line names the map and the rate:\n" + p.stderr)
    check(hierarchy(t("cmu.bvh")) == hierarchy(CMU_RIG), "the CMU output has the CMU rig's hierarchy")
    run("retarget", "--quiet", "--skeleton", "cmu", "--target", BANDAI_RIG, t("cmu.bvh"), t("home.bvh"))
    home = joints(tmp, t("home.bvh"), "bandai", "home")
    n = min(len(home), len(original))
    worst = 0.0
    for j, par in [(4, 1), (5, 2), (7, 4), (8, 5), (10, 7), (11, 8), (18, 16), (19, 17), (20, 18), (21, 19)]:
        u = home[:n, j] - home[:n, par]
        v = original[:n, j] - original[:n, par]
        cos = np.sum(u * v, axis=1) / np.linalg.norm(u, axis=1) / np.linalg.norm(v, axis=1)
        worst = max(worst, float(np.degrees(np.arccos(np.clip(cos, -1, 1))).max()))
    path = float(np.linalg.norm(home[:n, 0] - original[:n, 0], axis=1).max())
    print(f"Bandai -> CMU -> Bandai: limb bones within {worst:.2e} degrees, pelvis within {path:.4f} m")
    check(worst < 0.1, f"Bandai -> CMU -> Bandai: a limb bone turned by {worst} degrees")
    check(path < 0.02, f"Bandai -> CMU -> Bandai: the pelvis moved by {path} m")

    # Mixamo names, recognised without a map; --fps.
    names = {"Hips": "Hips", "Spine": "Spine", "Chest": "Spine1", "Neck": "Neck", "Head": "Head",
             "Shoulder_L": "LeftShoulder", "UpperArm_L": "LeftArm", "LowerArm_L": "LeftForeArm", "Hand_L": "LeftHand",
             "Shoulder_R": "RightShoulder", "UpperArm_R": "RightArm", "LowerArm_R": "RightForeArm", "Hand_R": "RightHand",
             "UpperLeg_L": "LeftUpLeg", "LowerLeg_L": "LeftLeg", "Foot_L": "LeftFoot", "Toes_L": "LeftToeBase",
             "UpperLeg_R": "RightUpLeg", "LowerLeg_R": "RightLeg", "Foot_R": "RightFoot", "Toes_R": "RightToeBase",
             "joint_Root": "Root"}
    with open(BANDAI_RIG) as f:
        rig_text = f.read()
    mixamo = re.sub(r"^(\s*(?:ROOT|JOINT)\s+)(\S+)", lambda m: m.group(1) + "mixamorig:" + names[m.group(2)], rig_text, flags=re.M)
    with open(t("mixamo.bvh"), "w") as f:
        f.write(mixamo)
    run("retarget", "--quiet", "--skeleton", "bandai", "--target", t("mixamo.bvh"), WALK, t("on_mixamo.bvh"))
    check(os.path.exists(t("on_mixamo.bvh")) and motion_section(t("on_mixamo.bvh")) == motion_section(t("self.bvh")),
          "the Mixamo-named rig gets the Bandai rig's channels")
    # --skeleton auto reads a clip of any rig: the Mixamo-named clip and a CMU clip read as their presets do.
    with open(WALK) as f:
        walk_text = f.read()
    with open(t("walk_mixamo.bvh"), "w") as f:
        f.write(re.sub(r"^(\s*(?:ROOT|JOINT)\s+)(\S+)", lambda m: m.group(1) + "mixamorig:" + names[m.group(2)], walk_text, flags=re.M))
    auto = joints(tmp, t("walk_mixamo.bvh"), "auto", "walk_auto")
    check(auto.shape == original.shape and np.array_equal(auto, original), "--skeleton auto on the Mixamo-named clip = --skeleton bandai")
    cmu_auto, cmu_preset = joints(tmp, CMU_RIG, "auto", "cmu_auto"), joints(tmp, CMU_RIG, "cmu", "cmu_preset")
    check(cmu_auto.shape == cmu_preset.shape and np.abs(cmu_auto - cmu_preset).max() < 1e-6, "--skeleton auto on a CMU clip = --skeleton cmu")
    run("retarget", "--quiet", "--skeleton", "auto", "--target", CMU_RIG, t("walk_mixamo.bvh"), t("mixamo_on_cmu.bvh"))
    check(os.path.exists(t("mixamo_on_cmu.bvh")) and motion_section(t("mixamo_on_cmu.bvh")) == motion_section(t("cmu.bvh")),
          "a Mixamo-named clip read with --skeleton auto retargets as the Bandai clip does")
    run("retarget", "--quiet", "--skeleton", "bandai", "--fps", "24", "--target", BANDAI_RIG, WALK, t("fps24.bvh"))
    check(os.path.exists(t("fps24.bvh")) and "Frame Time: 0.041666" in open(t("fps24.bvh")).read(), "--fps 24 writes 1/24 s frames")

    # A rig whose feet nothing recognises, and maps.
    odd = rig_text.replace("Foot_L", "Pied_G").replace("Foot_R", "Pied_D")
    with open(t("odd.bvh"), "w") as f:
        f.write(odd)
    p = run("retarget", "--skeleton", "bandai", "--target", t("odd.bvh"), WALK, t("x.bvh"), want=1)
    check("no joint for the required left_hip" in p.stderr and "odd.bvh" in p.stderr and p.stderr.count("\n") == 1,
          "an unrecognised rig names the missing joint in one line:\n" + p.stderr)
    with open(t("map.json"), "w") as f:
        json.dump({"base": "auto", "joints": {"Pied_G": "left_ankle", "Pied_D": "right_ankle"}}, f)
    run("retarget", "--quiet", "--skeleton", "bandai", "--target", t("odd.bvh"), "--map", t("map.json"), WALK, t("odd_out.bvh"))
    check(os.path.exists(t("odd_out.bvh")) and motion_section(t("odd_out.bvh")) == motion_section(t("self.bvh")),
          "the map naming the ankles gives the Bandai rig's channels")
    with open(t("bad.json"), "w") as f:
        f.write('{"joints": {"Pied_G": "left_foot_typo"}}')
    p = run("retarget", "--skeleton", "bandai", "--target", t("odd.bvh"), "--map", t("bad.json"), WALK, t("x.bvh"), want=1)
    check("bad.json" in p.stderr and 'joints."Pied_G"' in p.stderr, "a bad map names the file and the field:\n" + p.stderr)

    # generate --target, glTF, the viewer of several rigs.
    run("generate", "--quiet", "--text", "a person walks forward", "--seconds", "3", "--target", CMU_RIG,
        "--out", t("gen.bvh"), "--out", t("gen.glb"), "--out", t("gen.npy"))
    run("convert", "--to", "gltf", "--skeleton", "auto", t("walk_mixamo.bvh"), t("walk.gltf"))
    run("generate", "--quiet", "--text", "a person bows", "--seconds", "3", "--out", t("bow.glb"))
    check(hierarchy(t("gen.bvh")) == hierarchy(CMU_RIG), "generate --target writes the CMU rig's hierarchy")
    check(np.load(t("gen.npy")).shape == (60, 22, 3), "generate --target keeps .npy outputs as SMPL-22 joints")
    if subprocess.run(["node", "--version"], capture_output=True).returncode == 0 and \
            os.path.isdir(os.path.join(os.path.dirname(VALIDATOR), "node_modules", "gltf-validator")):
        v = subprocess.run(["node", VALIDATOR, t("gen.glb"), t("walk.gltf"), t("bow.glb")], capture_output=True, text=True)
        print(v.stdout.strip())
        check(v.returncode == 0 and v.stdout.count(": 0 errors, 0 warnings") == 3,
              "the validator passes generate's and convert's glTF:\n" + v.stdout + v.stderr)
    else:
        print("SKIPPED the glTF validator: not installed (scripts/setup.sh)")
    run("view", "--rig", t("self.bvh"), t("cmu.bvh"), "--output", t("two.html"))
    html = open(t("two.html")).read() if os.path.exists(t("two.html")) else ""
    check('"LeftToeBase"' in html and '"Toes_L"' in html, "view --rig draws both rigs")

    # Usage and data errors: one line, the exit status, nothing written.
    before = set(os.listdir(tmp))
    for cmd, want in [(["retarget", "--skeleton", "bandai", "--target", t("gen.npy"), WALK, t("e1.bvh")], 2),
                      (["retarget", "--skeleton", "bandai", "--target", t("missing.bvh"), WALK, t("e2.bvh")], 1),
                      (["retarget", "--skeleton", "bandai", "--target", BANDAI_RIG, WALK, t("e3.fbx")], 2),
                      (["retarget", "--target", BANDAI_RIG, WALK, t("e4.bvh")], 2),
                      (["retarget", "--skeleton", "bandai", "--target", BANDAI_RIG, "--preset", "bandai", "--map",
                        t("map.json"), WALK, t("e5.bvh")], 2),
                      (["retarget", "--skeleton", "bandai", "--target", BANDAI_RIG, "--units", "furlong", WALK, t("e6.glb")], 2),
                      (["retarget", "--skeleton", "bandai", "--target", BANDAI_RIG, "--fps", "nan", WALK, t("e7.bvh")], 2),
                      (["retarget", "--skeleton", "cmu", "--target", BANDAI_RIG, WALK, t("e8.bvh")], 1),
                      (["generate", "--text", "a person walks", "--map", t("map.json"), "--out", t("e9.bvh")], 2),
                      (["view", "--units", "cm", WALK, "--skeleton", "bandai", "--output", t("e10.html")], 2)]:
        p = run(*cmd, want=want)
        check(p.stderr.count("\n") == 1 and p.stderr.startswith("flowcomotion: error:"),
              f"{' '.join(cmd)}: expected one error line, got:\n{p.stderr}")
    check(set(os.listdir(tmp)) == before, f"failed commands left files: {sorted(set(os.listdir(tmp)) - before)}")

if failures:
    print("FAILED:\n" + "\n".join(failures))
    sys.exit(1)
print("retarget CLI: all checks passed")
