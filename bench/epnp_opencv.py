#!/usr/bin/env python3
"""EPnP reference cases, OpenCV's answers, and OpenCV's speed.

Generates LM-O-like PnP cases (9 points within a 10 cm object, depth 0.4 to 1.5 m, LINEMOD
intrinsics, 1 px Gaussian noise), solves each with cv2.solvePnP(..., SOLVEPNP_EPNP), and
  * with --write-fixture, writes them to crates/dpvl-geometry/tests/fixtures/epnp_opencv.json
    (the Rust test compares our accuracy with OpenCV's on exactly these cases);
  * with --compare BINARY, times OpenCV and `BINARY bench pnp --cases FIXTURE --json` on the
    same cases in this one run and prints the ratio.

Needs numpy and opencv-python-headless (bench/requirements.txt; scripts/bench-env.sh).
"""
import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
FIXTURE = ROOT / "crates/dpvl-geometry/tests/fixtures/epnp_opencv.json"
K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def make_cases(n, seed):
    rng = np.random.default_rng(seed)
    cases = []
    while len(cases) < n:
        pts = rng.uniform(-50.0, 50.0, size=(9, 3))
        r = random_rotation(rng)
        z = rng.uniform(400.0, 1500.0)
        t = np.array([rng.uniform(-0.2, 0.2) * z, rng.uniform(-0.15, 0.15) * z, z])
        cam = pts @ r.T + t
        uv = cam[:, :2] / cam[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        uv += rng.normal(0.0, 1.0, size=uv.shape)
        cases.append((pts, uv, r, t))
    return cases


def opencv_epnp(pts, uv):
    ok, rvec, tvec = cv2.solvePnP(pts, uv, K, None, flags=cv2.SOLVEPNP_EPNP)
    if not ok:
        return None
    return cv2.Rodrigues(rvec)[0], tvec.ravel()


def rotation_error_deg(a, b):
    c = (np.trace(a.T @ b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def time_opencv(cases, repeats):
    prepared = [(np.ascontiguousarray(p), np.ascontiguousarray(u)) for p, u, _, _ in cases]
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for p, u in prepared:
            cv2.solvePnP(p, u, K, None, flags=cv2.SOLVEPNP_EPNP)
        best = min(best, (time.perf_counter() - start) / len(prepared))
    return best * 1e6


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=2019)
    ap.add_argument("--write-fixture", action="store_true")
    ap.add_argument("--compare", metavar="BINARY", help="the dpvl binary to time against OpenCV")
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()

    cases = make_cases(args.cases, args.seed)
    if args.write_fixture:
        out = {"K": K.ravel().tolist(), "opencv": cv2.__version__, "seed": args.seed, "cases": []}
        for pts, uv, r, t in cases:
            sol = opencv_epnp(pts, uv)
            out["cases"].append({
                "points_3d": np.round(pts, 9).tolist(),
                "points_2d": np.round(uv, 9).tolist(),
                "R_gt": r.ravel().tolist(),
                "t_gt": t.tolist(),
                "R_opencv": None if sol is None else sol[0].ravel().tolist(),
                "t_opencv": None if sol is None else sol[1].tolist(),
            })
        FIXTURE.write_text(json.dumps(out, separators=(",", ":")))
        errs = [rotation_error_deg(np.array(c["R_gt"]).reshape(3, 3), np.array(c["R_opencv"]).reshape(3, 3))
                for c in out["cases"] if c["R_opencv"] is not None]
        print(f"wrote {FIXTURE} ({len(cases)} cases, OpenCV {cv2.__version__}); "
              f"OpenCV rotation error median {np.median(errs):.3f} deg, p95 {np.percentile(errs, 95):.3f} deg")

    if args.compare:
        cv_us = time_opencv(cases, args.repeats)
        rv = np.zeros(3)
        start = time.perf_counter()
        for _ in range(10000):
            cv2.Rodrigues(rv)
        overhead_us = (time.perf_counter() - start) / 10000 * 1e6
        res = subprocess.run([args.compare, "bench", "pnp", "--cases", str(FIXTURE), "--json"],
                             check=True, capture_output=True, text=True)
        ours = json.loads(res.stdout)
        print(f"OpenCV {cv2.__version__} EPnP: {cv_us:.2f} us/call (Python call included; "
              f"a trivial cv2.Rodrigues call costs {overhead_us:.2f} us)")
        for name in ("epnp", "epnp_refined"):
            o = ours[name]
            print(f"dpvl {name}: {o['us_per_call']:.2f} us/call, ratio to OpenCV {o['us_per_call'] / cv_us:.3f}; "
                  f"rotation error median {o['median_deg']:.3f} deg, p95 {o['p95_deg']:.3f} deg")
        o = ours["opencv_answers"]
        print(f"OpenCV (fixture answers): rotation error median {o['median_deg']:.3f} deg, p95 {o['p95_deg']:.3f} deg")
    if not (args.write_fixture or args.compare):
        ap.print_help()
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
