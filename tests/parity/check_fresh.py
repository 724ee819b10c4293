"""Regenerates every parity fixture into a scratch folder and compares it with the committed one, so the
fixtures can never drift from the generators that document them. Run by ctest (parity_fixtures_fresh):
    /usr/bin/python3 tests/parity/check_fresh.py
Exit 0 when every generator's output matches (float64 to 1e-12 relative), 1 otherwise, naming each file."""
import glob
import os
import subprocess
import sys
import tempfile

import numpy as np

here = os.path.dirname(os.path.abspath(__file__))
committed = os.path.join(here, "fixtures")
bad = []
with tempfile.TemporaryDirectory() as scratch:
    env = dict(os.environ, FCM_FIXTURES_OUT=scratch)
    generators = sorted(glob.glob(os.path.join(here, "gen_*.py")))
    for gen in generators:
        subprocess.run([sys.executable, gen], cwd=here, env=env, check=True)
    fresh = sorted(os.path.relpath(p, scratch) for p in glob.glob(os.path.join(scratch, "*", "*")))
    have = sorted(os.path.relpath(p, committed) for p in glob.glob(os.path.join(committed, "*", "*")))
    for name in sorted(set(fresh) ^ set(have)):
        bad.append(f"{name}: {'not committed' if name in fresh else 'committed but no generator writes it'}")
    for name in sorted(set(fresh) & set(have)):
        a, b = os.path.join(scratch, name), os.path.join(committed, name)
        if name.endswith(".npy"):
            x, y = np.load(a), np.load(b)
            if x.shape != y.shape or x.dtype != y.dtype or not np.allclose(x, y, rtol=1e-12, atol=1e-12, equal_nan=True):
                bad.append(f"{name}: differs from a fresh run")
        elif open(a, "rb").read() != open(b, "rb").read():
            bad.append(f"{name}: differs from a fresh run")
    print(f"{len(generators)} generators, {len(fresh)} files regenerated")
for line in bad:
    print("stale fixture:", line)
sys.exit(1 if bad else 0)
