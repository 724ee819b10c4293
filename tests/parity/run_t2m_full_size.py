"""ctest parity_t2m_full_size: a random checkpoint of the published T2M evaluator layout at full size
(finest.tar + GloVe subset, ~87 MB), converted by scripts/convert-t2m-evaluator.py into a temporary folder,
then the hidden Catch2 case "[.t2m-full-size]" loads it in C++ and compares with torch's embeddings.
    /usr/bin/python3 tests/parity/run_t2m_full_size.py build/tests/fcm_tests
"""
import os
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))


def main():
    if len(sys.argv) != 2:
        sys.exit("usage: run_t2m_full_size.py FCM_TESTS_BINARY")
    with tempfile.TemporaryDirectory(prefix="fcm-t2m-full-") as tmp:
        subprocess.run([sys.executable, os.path.join(HERE, "gen_t2m_evaluator.py"), "--full-size", tmp], check=True,
                       stdout=subprocess.DEVNULL)
        env = dict(os.environ, FCM_T2M_FULL_SIZE_DIR=tmp)
        return subprocess.run([sys.argv[1], "[.t2m-full-size]"], env=env).returncode


if __name__ == "__main__":
    sys.exit(main())
