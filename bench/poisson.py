"""Time poisson_blend against cv2.seamlessClone(NORMAL_CLONE) on 512² and 2048² RGB images.

Both solve the same problem (see tests/geometry/test_poisson.py for the convention mapping): a disk
mask of a quarter of the image, source and target the same size, ``center`` at the mask's
bounding-box centre, and ours blending under OpenCV's eroded mask. Median of 5 runs each, in
one process, the two solvers taking turns (so both see the same machine load); one warm-up
call each first (Dr.Jit compiles its kernels once, then caches them in ~/.drjit). The last
printed line is JSON: per size ``ours_ms``, ``opencv_ms``, ``ratio`` (ours / OpenCV),
``mean_abs_diff`` (8-bit units, over OpenCV's mask, against OpenCV's first call) and
``opencv_drift`` (OpenCV's first against its last call: its output is not repeatable).

    /work/venv/bin/python bench/poisson.py [--sizes 512 2048] [--runs 5]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from cm_mitsuba.geometry import poisson# selects libLLVM and starts Dr.Jit's LLVM backend

try:
    import cv2
except ImportError:  # OpenCV is optional: report ours alone
    cv2 = None


def test_images(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smooth 8-bit target and source with some texture, and a centred disk of area n²/4."""
    yy, xx = np.mgrid[:n, :n] / n
    t = np.stack([120 + 80 * np.sin(4 * xx) + 10 * np.sin(60 * yy), 90 + 60 * np.cos(3 * yy),
                  60 + 100 * xx * yy], -1)
    s = np.stack([200 - 90 * yy + 20 * np.sin(9 * xx), 40 + 120 * xx + 15 * np.cos(80 * xx),
                  150 + 50 * np.cos(7 * (xx + yy))], -1)
    r = n / (2 * np.sqrt(np.pi))
    mask = ((yy * n - (n - 1) / 2) ** 2 + (xx * n - (n - 1) / 2) ** 2) <= r * r
    return np.round(t).astype(np.uint8), np.round(s).astype(np.uint8), mask


def median_ms(solvers: dict, runs: int) -> dict:
    """Per solver: median milliseconds, the warm-up call's output and the last one's.

    The solvers take turns after one warm-up call each.
    """
    times = {name: [] for name in solvers}
    first = {name: fn() for name, fn in solvers.items()}
    last = dict(first)
    for _ in range(runs):
        for name, fn in solvers.items():
            start = time.perf_counter()
            last[name] = fn()
            times[name].append(time.perf_counter() - start)
    return {name: (float(np.median(times[name]) * 1e3), first[name], last[name])
            for name in solvers}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[512, 2048])
    parser.add_argument("--runs", type=int, default=5)
    args = parser.parse_args()
    if cv2 is None:
        print("OpenCV (cv2) is not installed: timing poisson_blend alone")
    report = {}
    for n in args.sizes:
        t8, s8, mask = test_images(n)
        ours_mask = mask
        if cv2 is not None:
            ours_mask = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=3) > 0
        t, s = t8.astype(np.float32), s8.astype(np.float32)
        solvers = {"ours": lambda: poisson.poisson_blend(t, s, ours_mask)}
        if cv2 is not None:
            ys, xs = np.nonzero(mask)
            center = (int(xs.min() + (np.ptp(xs) + 1) // 2), int(ys.min() + (np.ptp(ys) + 1) // 2))
            m8 = mask.astype(np.uint8) * 255
            solvers["opencv"] = lambda: cv2.seamlessClone(s8, t8, m8, center, cv2.NORMAL_CLONE)
        timings = median_ms(solvers, args.runs)
        ours_ms, ours, ours_last = timings["ours"]
        assert np.array_equal(ours, ours_last), "poisson_blend is deterministic"
        entry = {"ours_ms": round(ours_ms, 1), "masked_pixels": int(ours_mask.sum())}
        line = f"{n}x{n}x3, mask {mask.mean():.3f} of the image: ours {ours_ms:.1f} ms"
        if cv2 is not None:
            cv_ms, theirs, theirs_last = timings["opencv"]
            ours8 = np.clip(np.round(ours), 0, 255)
            diff = float(np.abs(ours8 - theirs)[mask].mean())
            # OpenCV's result changes from call to call (it reads memory it did not write,
            # measured with opencv-python 5.1 here): the diff uses its first call, and its
            # own drift between the first and the last call is reported beside it.
            drift = float(np.abs(theirs.astype(float) - theirs_last)[mask].mean())
            entry.update(opencv_ms=round(cv_ms, 1), ratio=round(ours_ms / cv_ms, 2),
                         mean_abs_diff=round(diff, 3), opencv_drift=round(drift, 3))
            line += (f", OpenCV {cv_ms:.1f} ms, ratio {ours_ms / cv_ms:.2f}, mean |diff| "
                     f"{diff:.2f} (OpenCV against itself: {drift:.2f})")
        print(line, flush=True)
        report[str(n)] = entry
    print(json.dumps(report))


if __name__ == "__main__":
    main()
