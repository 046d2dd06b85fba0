#!/usr/bin/env python3
"""Times the Python package against the NumPy + healpy path and against `hyperpose bench`.

    python3 crates/hyperpose-py/bench/bench.py [--runs 5] [--hyperpose target/release/hyperpose]
        [--out docs/results/python-bench.json]

Measures, each as the median of --runs:
- hyperpose.grid(5) against scripts/grid_reference.py's generate_healpix_grid(5) (NumPy + healpy);
- hyperpose.nearest for 10^6 rotations at level 5 against IPDF's nearest-grid-point rule in
  NumPy (argmax of |q·q_grid| over the whole grid), timed on 200 rotations and scaled up;
- Model.predict of one 64×64 image at level 5 (default model) against `hyperpose bench density
  --level 5 --checkpoint RUN`, the same work through the Rust library (the binding's overhead),
  and against plain `hyperpose bench density --level 5` (the grid MLP and its logsumexp alone).
Build the package in release first (`pip install ./crates/hyperpose-py`).
"""

import argparse
import importlib.util
import json
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

import hyperpose

REPO = pathlib.Path(__file__).resolve().parents[3]


def median_time(f, runs):
    times = []
    for _ in range(runs):
        s = time.perf_counter()
        f()
        times.append(time.perf_counter() - s)
    return statistics.median(times)


def reference_module():
    spec = importlib.util.spec_from_file_location("grid_reference", REPO / "scripts" / "grid_reference.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def quaternions(r):
    return hyperpose.matrix_to_quaternion(r)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--hyperpose", default=str(REPO / "target" / "release" / "hyperpose"))
    ap.add_argument("--out")
    args = ap.parse_args()
    result = {"command": " ".join([sys.executable, *sys.argv]), "runs": args.runs}

    ref = reference_module()
    result["grid5_python_s"] = median_time(lambda: hyperpose.grid(5), args.runs)
    result["grid5_numpy_healpy_s"] = median_time(lambda: ref.generate_healpix_grid(5), max(1, args.runs // 2))

    r = hyperpose.random_rotations(1_000_000, seed=0)
    hyperpose.nearest(r[:10], 5)  # builds and caches the level-5 grid
    result["nearest_1e6_level5_python_s"] = median_time(lambda: hyperpose.nearest(r, 5), args.runs)
    gq = quaternions(hyperpose.grid(5)).astype(np.float64)
    sample = quaternions(r[:200])

    def numpy_nearest():
        for chunk in np.array_split(sample, 20):
            np.abs(chunk @ gq.T).argmax(axis=1)

    t = median_time(numpy_nearest, 1)
    result["nearest_200_level5_numpy_s"] = t
    result["nearest_1e6_level5_numpy_s_extrapolated"] = t * 1_000_000 / 200

    with tempfile.TemporaryDirectory() as d:
        d = pathlib.Path(d)
        cfg = d / "cfg.toml"
        cfg.write_text("iterations = 1\nbatch_size = 2\nimage_size = 64\nqueries = 16\ncheckpoint_every = 0\n")
        subprocess.run([args.hyperpose, "train", "--quiet", "--config", str(cfg), "--out", str(d / "run")], check=True)
        model = hyperpose.Model.load(d / "run")
        image = np.random.default_rng(0).integers(0, 256, size=(64, 64, 3), dtype=np.uint8)
        model.predict(image, level=5)
        result["density_level5_python_s"] = median_time(lambda: model.predict(image, level=5), args.runs)
        def bench(*extra):
            out = subprocess.run(
                [args.hyperpose, "bench", "density", "--level", "5", "--runs", str(args.runs), *extra],
                check=True, capture_output=True, text=True,
            ).stdout
            return json.loads(out.strip().splitlines()[-1])["median_s"]

        # The same run and the same work in Rust (Predictor: preprocessing, features, grid,
        # normalisation), and the grid part alone on the default model.
        result["density_level5_rust_predictor_s"] = bench("--checkpoint", str(d / "run"))
        result["density_level5_hyperpose_bench_grid_only_s"] = bench()
    result["density_binding_overhead"] = result["density_level5_python_s"] / result["density_level5_rust_predictor_s"] - 1
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        pathlib.Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
