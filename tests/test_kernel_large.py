"""The large-n kernel (SIMD rows, threads) against the small-n kernel and the reference.

``evaluate`` takes it from ``LARGE_MIN_N`` vehicles on, on all threads from ``PARALLEL_MIN_N``;
``large_min_n=1`` and ``parallel_min_n=1`` force both at a size where the numpy reference is
cheap. It sums the same terms in another order, so it agrees with the small-n kernel to
rounding, not bit for bit.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from lbcs_control import ControlParams, Noise, evaluate, gradient_reference, lyapunov_all
from lbcs_control.controller import LARGE_MIN_N
from lbcs_control.kernels import field_kernel, field_kernel_large

R_V = 1.2530
FIELDS = ("f", "g", "v", "w", "kappa", "lyapunov")


def grid(rng: np.random.Generator, n: int, spacing: float) -> np.ndarray:
    """n vehicles on a square grid, jittered by +-0.05 m: every pair farther apart than 2 r_V."""
    side = int(math.ceil(math.sqrt(n)))
    ij = np.array([(i, j) for i in range(side) for j in range(side)][:n], dtype=float)
    return ij * spacing + rng.uniform(-0.05, 0.05, (n, 2))


def params_for(rng: np.random.Generator, n: int, xy: np.ndarray, *, per_pair: bool,
               form: str) -> ControlParams:
    c = xy.mean(axis=0)
    obstacles = np.array([[c[0] - 200.0, c[1], 4.0], [c[0], c[1] + 250.0, 6.0]])
    b = rng.uniform(5.0, 15.0, (n, n))
    return ControlParams.create(
        n=n, waypoints=np.array([[c[0] + 300.0, c[1] + 50.0], [c[0] + 600.0, c[1]]]),
        obstacles=obstacles, gamma=rng.uniform(0.05, 0.3, n),
        beta=(b + b.T) / 2 if per_pair else 10.0, zeta=2.0, form=form)


def rel_diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


@pytest.mark.parametrize("per_pair", [False, True], ids=["scalar-beta", "per-pair-beta"])
@pytest.mark.parametrize("form", ["exact", "paper"])
@pytest.mark.parametrize("xi", [0.0, 1.0])
def test_large_n_path_equals_small_n_kernel(per_pair, form, xi):
    """n = 300 with the threshold forced low; spacing 2.7 m makes Q_ij ~ 0.5 for neighbours,
    so with xi = 1 the noise floor acts on many pairs (slope 1/2 in the exact form)."""
    n = 300
    rng = np.random.default_rng(7)
    xy = grid(rng, n, 2.7)
    theta = rng.uniform(-np.pi, np.pi, n)
    params = params_for(rng, n, xy, per_pair=per_pair, form=form)
    noise = Noise.draw(rng, xi, n, params.obstacles.shape[0])
    if xi > 0.0:
        q = 0.5 * (np.sum((xy[:, None] - xy[None]) ** 2, axis=-1) - 4 * R_V ** 2)
        floored = (q + xi * noise.varpi < 0.5 * q) & ~np.eye(n, dtype=bool)
        assert floored.sum() > 100  # the floor is exercised, not only the plain branch
    ref_lyap = lyapunov_all(xy, params, noise)
    for p in (1, params.n_subsystems):
        small = evaluate(xy, theta, p, params, noise, large_min_n=n + 1)
        ref = gradient_reference(xy, p, params, noise)
        for parallel_min_n in (n + 1, 1):  # one thread, all threads
            large = evaluate(xy, theta, p, params, noise, large_min_n=1,
                             parallel_min_n=parallel_min_n)
            for name in FIELDS:
                assert rel_diff(getattr(large, name), getattr(small, name)) < 1e-12, name
            assert rel_diff(np.column_stack([large.f, large.g]), ref) < 1e-12
            assert rel_diff(large.lyapunov, ref_lyap) < 1e-12


@pytest.mark.parametrize("threads", [1, 2, 3])
@pytest.mark.parametrize("per_pair", [False, True], ids=["scalar-beta", "per-pair-beta"])
def test_field_kernel_large_any_thread_count(threads, per_pair):
    """Bands are split by rows; odd splits and a single thread give the same sums."""
    n = 101
    rng = np.random.default_rng(threads)
    xy = grid(rng, n, 3.0)
    params = params_for(rng, n, xy, per_pair=per_pair, form="exact")
    noise = Noise.draw(rng, 0.5, n, params.obstacles.shape[0])
    outs = []
    for kernel, extra in ((field_kernel, ()), (field_kernel_large, (threads,))):
        fg, lyap = np.empty((n, 2)), np.empty(params.n_subsystems)
        sums = kernel(xy, 0, params.waypoints, params.obstacles, params.alpha, params.delta,
                      params.gamma, params.beta, params.lam, params.zeta, params.r_v, True,
                      noise.xi, noise.varpi, noise.rho, fg, lyap, *extra)
        outs.append((fg, lyap, np.array(sums)))
    for got, want in zip(outs[1], outs[0]):
        assert rel_diff(got, want) < 1e-12


def test_small_n_keeps_the_one_thread_kernel_bit_for_bit():
    """Below the threshold evaluate is the kernel it always was: identical, not just close."""
    n = 50
    assert n < LARGE_MIN_N
    rng = np.random.default_rng(3)
    xy = grid(rng, n, 3.0)
    params = params_for(rng, n, xy, per_pair=False, form="exact")
    out = evaluate(xy, np.zeros(n), 1, params)
    fg, lyap = np.empty((n, 2)), np.empty(params.n_subsystems)
    quiet = Noise.none(n, params.obstacles.shape[0])
    field_kernel(xy, 0, params.waypoints, params.obstacles, params.alpha, params.delta,
                 params.gamma, params.beta, params.lam, params.zeta, params.r_v, True, 0.0,
                 quiet.varpi, quiet.rho, fg, lyap)
    assert np.array_equal(out.f, fg[:, 0]) and np.array_equal(out.g, fg[:, 1])
    assert np.array_equal(out.lyapunov, lyap)
