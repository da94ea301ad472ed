"""Fuzz the CLI for a while: damaged recordings and avatars, bad arguments (tests/fuzz_cases.py).

    python bench/fuzz_bench.py --cases 300 [--seed 1]

Prints the cases tried, the failures (each with its arguments and what went wrong) and the
slowest case; exits 1 when any case failed.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from fuzz_cases import case_stream, make_inputs, run_case  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cases", type=int, default=200)
    parser.add_argument("--seed", type=int, default=1, help="the test suite samples seed 0")
    parser.add_argument("--verbose", action="store_true", help="name each case before running it")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="pina-fuzz-") as folder:
        inputs = make_inputs(Path(folder))
        make = case_stream(inputs, args.seed)
        outcomes = []
        for k in range(args.cases):
            case = make(k)
            if args.verbose:
                print(f"case {k}: {case.name}: pina-studio {' '.join(case.argv)}", file=sys.stderr, flush=True)
            outcomes.append(run_case(case))
    failures = [o for o in outcomes if o.failure]
    for outcome in failures:
        print(f"FAIL {outcome.case.name}: {outcome.failure}\n     pina-studio {' '.join(outcome.case.argv)}")
    slowest = max(outcomes, key=lambda o: o.seconds)
    codes = {code: sum(o.code == code for o in outcomes) for code in sorted({o.code for o in outcomes}, key=str)}
    print(f"cases tried {len(outcomes)}, failures {len(failures)}, exit codes {codes}, "
          f"total {sum(o.seconds for o in outcomes):.1f} s")
    print(f"slowest case {slowest.seconds:.2f} s: {slowest.case.name} (pina-studio {' '.join(slowest.case.argv)})")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
