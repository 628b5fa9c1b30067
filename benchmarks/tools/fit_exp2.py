"""Fit of the polynomial in render_cpu.cpp's vexp2_poly: 2^f ~ 1 + f q(f) on [-1/2, 1/2].

    python -m benchmarks.tools.fit_exp2 [degree]     (default 6)

Minimax in relative error by Lawson's iteratively reweighted least squares on Chebyshev
nodes (float64), then the coefficients rounded to float32 and the error measured for
Horner's scheme in float32 with fused multiply-adds (one rounding per step), in ulps of the
float32 result. Degree 6 gives 1.97e-9 in exact arithmetic and at most 0.93 ulp evaluated;
degree 5 9e-8 and 2.0 ulp.
"""

from __future__ import annotations

import sys

import numpy as np

from benchmarks.tools import asked_for_help


def fit(degree: int, iterations: int = 300) -> np.ndarray:
    f = np.cos(np.linspace(0.0, np.pi, 4000)) * 0.5
    y = 2.0 ** f
    A = np.stack([f ** k for k in range(1, degree + 1)], 1) / y[:, None]  # relative error
    b = (y - 1.0) / y
    w = np.ones_like(f)
    for _ in range(iterations):
        sw = np.sqrt(w)
        c, *_ = np.linalg.lstsq(A * sw[:, None], b * sw, rcond=None)
        w = w * (np.abs(A @ c - b) + 1e-30)
        w /= w.sum()
    print(f"degree {degree}: max relative error {np.abs(A @ c - b).max():.3g} (exact arithmetic)")
    return c.astype(np.float32)


def horner_f32(c: np.ndarray, f: np.ndarray) -> np.ndarray:
    """1 + f (c1 + f (c2 + ...)) in float32, each step a fused multiply-add."""
    p = np.full_like(f, c[-1])
    for k in range(len(c) - 2, -1, -1):
        p = (p.astype(np.float64) * f + np.float64(c[k])).astype(np.float32)
    return (p.astype(np.float64) * f + 1.0).astype(np.float32)


def main() -> None:
    if asked_for_help(__doc__):
        return
    degree = int(sys.argv[1]) if len(sys.argv) > 1 else 6
    c = fit(degree)
    f = np.linspace(-0.5, 0.5, 200001).astype(np.float32)
    exact = 2.0 ** f.astype(np.float64)
    ulp = np.spacing(exact.astype(np.float32)).astype(np.float64)
    err = np.abs(horner_f32(c, f) - exact) / ulp
    print(f"float32 Horner: max {err.max():.3f} ulp")
    print("coefficients, highest first:", ", ".join(f"{v:.9e}f" for v in c[::-1]))


if __name__ == "__main__":
    main()
