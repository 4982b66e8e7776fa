"""How long ``import rotorswarm.control`` takes (issue 13: it loaded numba and the solvers eagerly, ~4 s).

Each sample is a fresh interpreter (``subprocess``) timing the import alone with ``time.perf_counter``
(interpreter start-up excluded); the median of ``--repeat`` samples (default 5) is reported. With
``--before``, the same is measured on the committed tree (``git archive HEAD src`` unpacked into a
temporary folder and put first on ``PYTHONPATH``), so that the figure before the lazy imports and the one
after come from the same machine, in the same run. Also listed: which heavy modules the import loaded.

Run: ``python benchmarks/bench_import.py [--before] [--repeat 5]``.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

from common import save

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numba", "scipy", "casadi", "daqp", "llvmlite")
PROBE = (
    "import json, sys, time; t0 = time.perf_counter(); import rotorswarm.control; dt = time.perf_counter() - t0; "
    f"print(json.dumps([dt, [m for m in {HEAVY!r} if m in sys.modules], rotorswarm.control.__file__]))"
)


def sample(src: Path) -> tuple[float, list[str]]:
    """One fresh interpreter's import time (s) of ``rotorswarm.control`` from ``src``, and the heavy modules loaded."""
    env = {**os.environ, "PYTHONPATH": str(src)}
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, check=True, env=env, cwd=src)
    dt, heavy, where = json.loads(out.stdout.strip().splitlines()[-1])
    if not Path(where).resolve().is_relative_to(src.resolve()):
        raise RuntimeError(f"imported {where}, not the tree under {src}")
    return float(dt), heavy


def measure(src: Path, repeat: int) -> dict:
    samples = [sample(src) for _ in range(repeat)]
    times = [s[0] for s in samples]
    return {"median_s": statistics.median(times), "samples_s": times, "heavy_modules": samples[-1][1]}


def committed_src(tmp: Path) -> Path:
    """``git archive HEAD src`` unpacked under ``tmp``: the package as committed, before this tree's edits."""
    tar = subprocess.run(["git", "archive", "HEAD", "src"], capture_output=True, check=True, cwd=ROOT).stdout
    with tarfile.open(fileobj=io.BytesIO(tar)) as tf:
        tf.extractall(tmp, filter="data")
    return tmp / "src"


def main(argv: list[str] | None = None) -> None:
    """Run the benchmark (``argv``: its options; none under ``run_all``)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="fresh interpreters per measurement (default 5)")
    ap.add_argument("--before", action="store_true", help="also measure the committed tree (git archive HEAD)")
    args = ap.parse_args([] if argv is None else argv)
    result = {"repeat": args.repeat}
    if args.before:
        with tempfile.TemporaryDirectory() as tmp:
            src = committed_src(Path(tmp))
            sample(src)  # warm the file cache and numba's on-disk cache, not counted
            result["before"] = measure(src, args.repeat)
    sample(ROOT / "src")
    result["after"] = measure(ROOT / "src", args.repeat)
    for key in ("before", "after"):
        if key in result:
            r = result[key]
            print(
                f"{key:>6}: import rotorswarm.control  median {r['median_s']:.3f} s of {args.repeat}, heavy: {r['heavy_modules']}"
            )
    if "before" in result:
        print(f"speed-up: {result['before']['median_s'] / result['after']['median_s']:.1f}x")
    print(f"wrote {save('bench_import', result)}")


if __name__ == "__main__":
    main(sys.argv[1:])
