"""The peer of `ibl-gpu tune` for the paper's GA: the GA of the classic MATLAB GA-PID program the
paper builds on (docs/model.md section 5: proportional reproduction, arithmetic crossover of
consecutive pairs, uniform mutation, the best written into the last slot), in numpy, over the
numba batch evaluator of benches/numba_baseline.py (the same loop and J, f32, every core).
Timed after the JIT compile, as numba_baseline.py times the kernel; run it on the same machine in
the same session as `ibl-gpu bench` / `ibl-gpu tune`, so that the ratio is what counts.

    python3 -m venv /tmp/nb && /tmp/nb/bin/pip install numba scipy
    /tmp/nb/bin/python benches/numba_ga.py                   # 4096 x 100 (Liu's GA at size), 5 runs
    /tmp/nb/bin/python benches/numba_ga.py --pop 30          # the paper's 30 x 100

It prints the fastest and the median whole run, the GA's own share (time outside the evaluator)
and the best J reached (f32, as the evaluator gives it).
"""

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from numba_baseline import TS, costs, discretise  # noqa: E402

BOX_LO = np.array([0.0, 0.0, 0.0])
BOX_HI = np.array([20.0, 1.0, 1.0])  # kp, kd, ki (docs/model.md section 3)


def ga(pop, generations, pc, pm, seed, disc, horizon):
    """One run; returns (best J, wall s, evaluator s)."""
    phi, gam_a, gam_b, d = disc
    args = (phi.astype(np.float32), gam_a.astype(np.float32), gam_b.astype(np.float32), d, horizon, TS)
    rng = np.random.default_rng(seed)
    t_start = time.perf_counter()
    t_eval = 0.0
    x = BOX_LO + (BOX_HI - BOX_LO) * rng.random((pop, 3))
    out = np.zeros(pop, np.float32)
    best_j, best_x = np.inf, x[0].copy()
    for g in range(generations):
        g32 = x.astype(np.float32)
        t0 = time.perf_counter()
        costs(np.ascontiguousarray(g32[:, 0]), np.ascontiguousarray(g32[:, 1]),
              np.ascontiguousarray(g32[:, 2]), *args, out)
        t_eval += time.perf_counter() - t0
        j = out.astype(np.float64)
        i = int(np.argmin(j))
        if j[i] < best_j:
            best_j, best_x = j[i], x[i].copy()
        if g == generations - 1:
            break
        # 1. fitness; 2. proportional reproduction: floor(f / sum f N) copies, the remaining
        # slots to the largest remainders; the new population best first.
        f = 1.0 / (j + 1e-10)
        share = f / f.sum() * pop
        copies = np.floor(share).astype(np.int64)
        rest = pop - copies.sum()
        if rest > 0:
            order = np.lexsort((np.arange(pop), -(share - copies)))
            copies[order[:rest]] += 1
        by_fitness = np.argsort(-f, kind="stable")
        chosen = np.repeat(by_fitness, copies[by_fitness])
        y = x[chosen].copy()
        # 3. arithmetic crossover of consecutive pairs with probability pc.
        half = pop // 2
        a = rng.random(half)[:, None]
        cross = rng.random(half) < pc
        p, q = y[0:2 * half:2].copy(), y[1:2 * half:2].copy()
        y[0:2 * half:2] = np.where(cross[:, None], a * q + (1 - a) * p, p)
        y[1:2 * half:2] = np.where(cross[:, None], a * p + (1 - a) * q, q)
        y[-1] = best_x
        # 4. per-gene mutation with probability pm: a uniform draw from the box.
        m = rng.random((pop, 3)) < pm
        y = np.where(m, BOX_LO + (BOX_HI - BOX_LO) * rng.random((pop, 3)), y)
        y[-1] = best_x
        x = y
    return best_j, time.perf_counter() - t_start, t_eval


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pop", type=int, default=4096)
    ap.add_argument("--generations", type=int, default=100)
    ap.add_argument("--horizon", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--pc", type=float, default=0.9)
    ap.add_argument("--pm", type=float, default=0.033)
    a = ap.parse_args()
    disc = discretise(TS)
    # The JIT compile (and a whole warm-up run) before any timing.
    ga(a.pop, 2, a.pc, a.pm, 0, disc, a.horizon)
    runs = sorted((ga(a.pop, a.generations, a.pc, a.pm, s + 1, disc, a.horizon)
                   for s in range(a.repeat)), key=lambda r: r[1])
    best_j, wall, ev = runs[0]
    med = runs[len(runs) // 2][1]
    print(f"numba paper GA, {a.pop} x {a.generations}, P {a.horizon}: fastest {wall * 1e3:.2f} ms, "
          f"median {med * 1e3:.2f} ms, GA's own share {100 * (wall - ev) / wall:.0f} %, "
          f"best J (f32) {best_j:.4f} (fastest run)")


if __name__ == "__main__":
    main()
