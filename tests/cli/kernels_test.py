"""The matrix kernels through `flowcomotion generate` with the bundled model: every kernel this CPU runs,
forced by the FCM_ISA environment variable (scalar = Eigen's product, avx2, avx512) and by --precision bf16,
names itself in the timing line and gives the same motion within its accuracy; a bad FCM_ISA or a precision
the kernels cannot run is one clear line. Run by ctest:
    /usr/bin/python3 tests/cli/kernels_test.py --binary build/examples/flowcomotion
"""
import argparse
import os
import subprocess
import sys
import tempfile

import numpy as np

ap = argparse.ArgumentParser()
ap.add_argument("--binary", required=True)
args = ap.parse_args()

flags = set()
with open("/proc/cpuinfo") as f:
    for line in f:
        if line.startswith("flags"):
            flags = set(line.split(":", 1)[1].split())
            break
has = {"avx2": {"avx2", "fma"} <= flags, "avx512": "avx512f" in flags, "bf16": {"avx512f", "avx512_bf16"} <= flags}

failures = []
PROMPT = "a person walks forward, then turns left"


def generate(out, isa=None, precision=None, want=0):
    env = dict(os.environ)
    env.pop("FCM_ISA", None)
    if isa is not None:
        env["FCM_ISA"] = isa
    cmd = [args.binary, "generate", "--text", PROMPT, "--seconds", "4", "--seed", "3", "--out", out]
    if precision:
        cmd += ["--precision", precision]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if p.returncode != want:
        failures.append(f"FCM_ISA={isa} --precision {precision}: exit {p.returncode}, wanted {want}\n{p.stderr[-1500:]}")
    return p


with tempfile.TemporaryDirectory(prefix="fcm-kernels-") as tmp:
    runs = {}  # name -> (joints, stderr)
    cases = [("scalar", "scalar", None, "eigen kernel, fp32")]
    if has["avx2"]:
        cases.append(("avx2", "avx2", None, "avx2 kernel, fp32"))
    if has["avx512"]:
        cases.append(("avx512", "avx512", None, "avx512 kernel, fp32"))
    best = "avx512" if has["avx512"] else "avx2" if has["avx2"] else "eigen"
    cases.append(("default", None, None, f"{best} kernel, fp32"))
    if has["bf16"]:
        cases.append(("bf16", None, "bf16", "avx512_bf16 kernel, bf16"))
    for name, isa, precision, expect in cases:
        out = os.path.join(tmp, name + ".npy")
        p = generate(out, isa, precision)
        if p.returncode != 0:
            continue
        if expect not in p.stderr:
            failures.append(f"{name}: the timing line does not say '{expect}': {p.stderr.strip()[-400:]}")
        runs[name] = np.load(out)

    ref = runs.get("scalar")
    if ref is None:
        failures.append("the Eigen (FCM_ISA=scalar) run gave no motion to compare with")
    else:
        for name, joints in runs.items():
            if joints.shape != ref.shape or not np.all(np.isfinite(joints)):
                failures.append(f"{name}: joints of shape {joints.shape} (finite: {np.all(np.isfinite(joints))}), "
                                f"wanted {ref.shape}")
                continue
            diff = float(np.abs(joints - ref).max())
            # fp32 kernels differ from Eigen's product in the order of their sums only (~1e-6 relative per
            # product); through 40 ODE steps and the decoder that stays far below a millimetre. bf16 rounds
            # every product's operands: measured 8.6-12 mm on this prompt and seed, bound 5 cm (docs/benchmarks.md
            # has the spread over 48 prompts x 4 seeds).
            bound = 0.05 if name == "bf16" else 1e-3
            print(f"{name}: max |joints - eigen's| = {diff * 1000:.3f} mm (bound {bound * 1000:.0f} mm)")
            if diff > bound:
                failures.append(f"{name}: joints differ from Eigen's by {diff:.4f} m, more than {bound} m")
            if name == "bf16" and diff == 0.0:
                failures.append("bf16: the joints equal fp32's exactly: the bf16 kernel did not run")

    # Errors: one line naming the variable or option and what is expected.
    p = generate(os.path.join(tmp, "bad.npy"), isa="sse9", want=1)
    if "FCM_ISA" not in p.stderr or "'sse9'" not in p.stderr or len(p.stderr.strip().splitlines()) != 1:
        failures.append(f"FCM_ISA=sse9: wanted one line naming FCM_ISA and 'sse9', got: {p.stderr.strip()}")
    if os.path.exists(os.path.join(tmp, "bad.npy")):
        failures.append("FCM_ISA=sse9 left an output behind")
    p = generate(os.path.join(tmp, "bad.npy"), isa="avx2", precision="bf16", want=2)
    if "--precision bf16" not in p.stderr or "FCM_ISA" not in p.stderr:
        failures.append(f"--precision bf16 under FCM_ISA=avx2: wanted the reason, got: {p.stderr.strip()}")
    p = generate(os.path.join(tmp, "bad.npy"), precision="fp16", want=2)
    if "--precision" not in p.stderr:
        failures.append(f"--precision fp16: wanted an error naming --precision, got: {p.stderr.strip()}")

for f in failures:
    print("FAIL:", f)
print(f"kernels: {len(failures)} failures")
sys.exit(1 if failures else 0)
