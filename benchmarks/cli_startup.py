"""CLI start-up: `linslam --help` wall time, beside the bare interpreter's, same run.

    .venv/bin/python -m benchmarks.cli_startup [--repeats 15]

Each round runs, in a fresh process, `python -c pass` (the interpreter alone),
`linslam --help` (the console script of this environment) and `python -c "import numpy"`
(a reference: what importing the math alone costs); the table gives the median and the
minimum of each. Target (issue 14): `linslam --help` under 0.5 s.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

TARGET_S = 0.5


def _seconds(command: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15, help="rounds (median shown)")
    args = parser.parse_args(argv)
    script = Path(sys.executable).with_name("linslam")
    commands = {
        "python -c pass": [sys.executable, "-c", "pass"],
        "linslam --help": [str(script), "--help"],
        "python -c 'import numpy'": [sys.executable, "-c", "import numpy"],
    }
    times: dict[str, list[float]] = {name: [] for name in commands}
    for _ in range(args.repeats):  # interleaved, so that the machine's load hits all alike
        for name, command in commands.items():
            times[name].append(_seconds(command))
    print(f"{'command':<28} {'median s':>9} {'min s':>7}")
    for name, values in times.items():
        print(f"{name:<28} {statistics.median(values):9.3f} {min(values):7.3f}")
    median = statistics.median(times["linslam --help"])
    status = "MET" if median < TARGET_S else "NOT MET"
    print(f"target: linslam --help < {TARGET_S} s (median): {status}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
