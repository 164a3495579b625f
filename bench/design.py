"""Benchmark of the LMI design: solve time for 2, 4 and 8 vertices, against a bare cvxpy script.

Run: ``.venv/bin/python bench/design.py [--repeats 10]``.

For each vertex count it prints the median over the repeats of

* ``design_lmi`` (the product: parametrised cvxpy problem built once and
  reused, solve, numpy certificate; the eps/2 sensitivity solve is off so the
  same single problem is compared), wall time;
* a bare cvxpy script for the same problem (constants, no Parameters: built
  and solved from scratch each time, no certificate), wall time;

and the ratio product / bare (target <= 1.2), plus the first (cold) call of
``design_lmi``, which pays cvxpy's one-off canonicalisation of the
parametrised problem. Target: <= 50 ms for 2 vertices. Figures, not asserts.
"""

from __future__ import annotations

import argparse
import statistics
import time

import cvxpy as cp
import numpy as np

from rig.design.certificate import scale_model
from rig.design.lmi import DEFAULT_EPS, DEFAULT_SCALING, design_lmi, design_vertices
from rig.params import Config

CASES: dict[int, dict[str, tuple[float, float]]] = {
    2: {"K_s": (135.0, 450.0)},
    4: {"K_s": (135.0, 450.0), "m_pc": (0.5, 0.6)},
    8: {"K_s": (135.0, 450.0), "m_pc": (0.5, 0.6), "m_ac": (1.1, 1.2)},
}


def config_for(uncertain: dict[str, tuple[float, float]]) -> Config:
    """The paper's config with the given intervals."""
    cfg = Config(uncertainty={})
    for name, (lo, hi) in uncertain.items():
        cfg = cfg.with_uncertainty(name, lo, hi)
    return cfg


def bare_cvxpy(config: Config) -> np.ndarray:
    """The same LMI (13), scaled and regularised, written as a plain cvxpy script; returns K."""
    s = np.array(DEFAULT_SCALING)
    beta = config.design.beta
    vertices, _ = design_vertices(config)
    x0 = np.array([1.0, 1.0, 0.0, 0.0])
    W = np.outer(x0, x0) + DEFAULT_EPS * np.eye(4)
    Q = np.diag(s * np.array(config.design.Q) * s)
    P = cp.Variable((4, 4), symmetric=True)
    Y = cp.Variable((1, 4))
    X = cp.Variable((1, 1), symmetric=True)
    cons = [P >> 0]
    for A, B in vertices:
        As, Bs = scale_model(A, B, s)
        M = As @ P + P @ As.T - (Bs / beta) @ Y - Y.T @ (Bs / beta).T + W
        cons.append(0.5 * (M + M.T) << 0)
    RY = np.sqrt(config.design.R) / beta * Y
    cons.append(cp.bmat([[X, RY], [RY.T, P]]) >> 0)
    cp.Problem(cp.Minimize(cp.trace(Q @ P) + cp.trace(X)), cons).solve(solver="CLARABEL")
    return (np.linalg.solve(P.value, Y.value.T).T / beta / s).ravel()


def median_ms(fn, repeats: int) -> tuple[float, object]:
    """Median wall time of ``fn()`` in ms, and its last result."""
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(1e3 * (time.perf_counter() - t0))
    return statistics.median(times), out


def main() -> None:
    """Print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args()
    print(f"LMI design (eq. 13), Clarabel, median of {args.repeats}; wall times in ms")
    print(
        f"{'vertices':>8} {'cold':>8} {'design_lmi':>11} {'solver':>8} {'bare cvxpy':>11}"
        f" {'ratio':>7} {'cold/bare':>9} {'|dK|/|K|':>9}"
    )
    for n_vertices, uncertain in CASES.items():
        cfg = config_for(uncertain)
        t0 = time.perf_counter()
        design_lmi(cfg, check_sensitivity=False)
        cold = 1e3 * (time.perf_counter() - t0)
        ours, result = median_ms(lambda cfg=cfg: design_lmi(cfg, check_sensitivity=False), args.repeats)
        solver_ms = 1e3 * result.solve_time_s  # type: ignore[attr-defined]
        bare, K_bare = median_ms(lambda cfg=cfg: bare_cvxpy(cfg), args.repeats)
        dK = float(np.linalg.norm(result.K - K_bare) / np.linalg.norm(K_bare))  # type: ignore[attr-defined]
        print(
            f"{n_vertices:>8} {cold:>8.1f} {ours:>11.1f} {solver_ms:>8.1f} {bare:>11.1f}"
            f" {ours / bare:>7.2f} {cold / bare:>9.2f} {dK:>9.1e}"
        )
    print("targets: <= 50 ms for 2 vertices; ratio design_lmi / bare <= 1.2")
    print("cold: first design_lmi call of that shape (builds and canonicalises the parametrised problem once)")
    print("|dK|/|K|: relative difference between the two gains (same problem)")


if __name__ == "__main__":
    main()
