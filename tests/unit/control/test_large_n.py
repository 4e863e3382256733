"""Large n: the large-n kernel (SIMD rows, threads) and the noise drawn into a kept buffer.

``evaluate`` takes the kernel from ``LARGE_MIN_N`` vehicles on, on all threads from
``PARALLEL_MIN_N``; ``large_min_n=1`` and ``parallel_min_n=1`` force both at a size where the
numpy reference is cheap. It sums the same terms in another order, so it agrees with the small-n
kernel to rounding, not bit for bit. The noise drawn into a buffer is the same numbers, bit for
bit, as without one: a seed gives the run it always gave.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from lbcs_control import (
    ControlParams, Noise, SwitchConfig, SwitchingState, evaluate, gradient_reference, lyapunov_all,
)
from lbcs_control.controller import LARGE_MIN_N
from lbcs_control.kernels import field_kernel, field_kernel_large
from lbcs_control.loop import NOISE_BUFFER_MIN_N, SwitchedController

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


@pytest.mark.parametrize("bit_generator", [np.random.PCG64, np.random.MT19937])
@pytest.mark.parametrize(("n", "q"), [(1, 2), (2, 0), (7, 3), (120, 5)])
def test_noise_drawn_into_a_buffer_is_the_same_noise(bit_generator, n, q):
    """PCG64 skips the lower triangle (advance), MT19937 cannot and draws it; both give the
    numbers of the plain draw and leave the generator where the plain draw does, draw after draw."""
    plain, buffered = np.random.Generator(bit_generator(5)), np.random.Generator(bit_generator(5))
    out = np.full((n, n), np.nan)
    for _ in range(3):
        want = Noise.draw(plain, 0.4, n, q)
        got = Noise.draw(buffered, 0.4, n, q, out=out)
        assert got.varpi is out
        assert np.array_equal(got.varpi, want.varpi) and np.array_equal(got.rho, want.rho)
        assert got.xi == want.xi == 0.4
        assert str(buffered.bit_generator.state) == str(plain.bit_generator.state)
    Noise(got.xi, got.varpi, got.rho)  # passes the checks: symmetric, in [-1, 1]


def test_noise_buffer_must_fit():
    rng = np.random.default_rng(0)
    for bad in (np.empty((4, 5)), np.empty((5, 5), dtype=np.float32), np.empty((5, 5)).T[:, :],
                np.empty((10, 10))[::2, ::2]):
        with pytest.raises(ValueError, match="out must be"):
            Noise.draw(rng, 0.5, 5, 1, out=bad)


def test_controller_noise_at_large_n_is_the_seeded_noise():
    """From NOISE_BUFFER_MIN_N vehicles the controller draws into its buffer: the commands are
    those of evaluate with Noise.draw from the same seed, tick after tick, bit for bit."""
    n = NOISE_BUFFER_MIN_N
    rng = np.random.default_rng(2)
    xy = grid(rng, n, 3.0)
    theta = rng.uniform(-np.pi, np.pi, n)
    params = params_for(rng, n, xy, per_pair=False, form="exact")
    waypoints = np.column_stack([params.waypoints, np.full(params.n_subsystems, 4.0)])
    sw = SwitchingState(waypoints=waypoints, c0=xy.mean(axis=0), config=SwitchConfig())
    ctrl = SwitchedController(params, sw, xi=0.7, seed=9)
    reference = np.random.default_rng(9)
    for k in range(3):
        res = ctrl.tick(0.5 * k, xy, theta, np.ones(n, bool))
        noise = Noise.draw(reference, 0.7, n, params.obstacles.shape[0])
        want = evaluate(xy, theta, res.p, params, noise)
        assert np.array_equal(res.v, want.v) and np.array_equal(res.w, want.w)
        assert np.array_equal(res.lyapunov, want.lyapunov)
    ctrl.set_noise(0.0)
    assert ctrl._varpi is None  # the n x n buffer is let go once the noise is off
