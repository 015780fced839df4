"""The long fuzz run: ``tests/test_fuzz.py`` (and the mock's own fuzz tests) for minutes, with fresh seeds.

One job: run the same hypothesis fuzz tests CI runs (a couple of hundred examples each) for much
longer, round after round with a new seed each round, and report. Each round is one pytest process
with ``SKYRELAY_FUZZ_EXAMPLES`` examples per test; a failing round stops the run and prints the
pytest output (hypothesis prints the falsifying example and the seed to reproduce it).

Usage::

    python benchmarks/fuzz_long.py --minutes 10             # about 10 minutes, all fuzz tests
    python benchmarks/fuzz_long.py --minutes 60 --examples 20000 -k controller

Prints one JSON line per round: ``{"round": r, "seed": s, "examples_per_test": n, "tests": t,
"wall_s": w, "ok": true}``, then a summary line ``{"rounds": ..., "examples_total": ..., "ok": ...}``.
Exit code 0 when every round passed, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: The fuzz tests: the receive paths of the mock and of the controller.
FUZZ_TESTS = ["tests/test_fuzz.py",
              "tests/test_mock_signing.py::test_random_and_mutated_frames_never_raise_or_act",
              "tests/test_mock_faults.py::test_fuzzed_frames_with_valid_crc_never_raise"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="wall-clock budget (default 10)")
    parser.add_argument("--examples", type=int, default=5000, help="examples per test per round (default 5000)")
    parser.add_argument("-k", dest="keyword", default=None, help="pytest -k expression to select tests")
    parser.add_argument("--seed", type=int, default=None, help="seed of the round seeds (default: random)")
    args = parser.parse_args(argv)
    if not (args.minutes > 0 and args.examples > 0):
        parser.error("--minutes and --examples must be > 0")

    deadline = time.monotonic() + 60.0 * args.minutes
    rng = random.Random(args.seed)
    env = dict(os.environ, SKYRELAY_FUZZ_EXAMPLES=str(args.examples))
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    rounds = examples_total = 0
    ok = True
    while time.monotonic() < deadline:
        seed = rng.randrange(2**32)  # with --seed, the same sequence of rounds again
        remaining_s = deadline - time.monotonic()
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--hypothesis-seed={seed}",
               *FUZZ_TESTS]
        if args.keyword:
            cmd += ["-k", args.keyword]
        t0 = time.monotonic()
        try:
            proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True,
                                  timeout=max(60.0, remaining_s + 120.0))
        except subprocess.TimeoutExpired:
            print(json.dumps({"round": rounds + 1, "seed": seed, "ok": False, "error": "round timed out"}))
            ok = False
            break
        wall_s = time.monotonic() - t0
        passed = re.search(r"(\d+) passed", proc.stdout)
        n_tests = int(passed.group(1)) if passed else 0
        rounds += 1
        round_ok = proc.returncode == 0
        examples_total += n_tests * args.examples if round_ok else 0
        print(json.dumps({"round": rounds, "seed": seed, "examples_per_test": args.examples, "tests": n_tests,
                          "wall_s": round(wall_s, 1), "ok": round_ok}), flush=True)
        if not round_ok:
            sys.stderr.write(proc.stdout[-20000:] + proc.stderr[-5000:])
            ok = False
            break
    print(json.dumps({"rounds": rounds, "examples_total": examples_total, "ok": ok}), flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
