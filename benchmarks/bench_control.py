"""Cost of one servo tick of the controllers, from Python, against the servo period.

PI alone and PI + repetitive controller with a 4th-order q and an 8th-order b
(the paper's structure), measured side by side in one run.

    python benchmarks/bench_control.py
"""

from __future__ import annotations

import os
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from afmsim import control as c  # noqa: E402

T = 2e-4


def per_tick(ctrl, n: int = 200000) -> float:
    e = np.random.default_rng(0).normal(0, 1e-9, 1000).tolist()
    upd = ctrl.update
    t0 = time.perf_counter()
    for i in range(n):
        upd(e[i % 1000])
    return (time.perf_counter() - t0) / n


def main() -> None:
    g = c.paper_filters()["G_stage"]
    pt = c.tune_pi_performance(g)
    kp, ki = pt.kp, pt.ki
    qd = c.design_q("fir", cutoff_hz=80.0, dt=T)
    q = qd.q
    b = c.design_b(g, c.pi_filter(kp, ki, T))
    pi = c.PIRC(kp, ki, T)
    rc = c.PIRC(kp, ki, T, q=q, b=b, period=5000, nq=qd.nq, nb=4, rc_enabled=True)
    t_pi, t_rc = per_tick(pi), per_tick(rc)
    print(f"{'controller':36s} {'us / tick':>10s} {'of T':>8s}")
    print(f"{'PI':36s} {t_pi * 1e6:10.3f} {t_pi / T:8.4f}")
    label = f"PI + RC (FIR q: {len(q.sos())} sections; b order {b.den.size - 1})"
    print(f"{label:36s} "
          f"{t_rc * 1e6:10.3f} {t_rc / T:8.4f}")
    print(f"{'ratio PI+RC / PI':36s} {t_rc / t_pi:10.2f}")


if __name__ == "__main__":
    main()
