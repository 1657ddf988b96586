"""The adaptive step's array work, on numpy or compiled: the RBF features S(q) of five
joints on a full grid, W + G S^T (Eq. 23's rank-one update) and kappa = W S + b.

The numpy functions here are the reference; `controller.kernels_numba` has the same
arithmetic compiled with numba, and both give the same numbers, bit for bit. Which runs,
`RCM_CONSOLE_KERNELS` or `use`: "auto" (the default: numba when it is installed, the
`fast` extra, and its results agree with numpy's on this machine), "numba" (an error
when it cannot be used) or "numpy". Loading numba and the compiled functions takes about
a second: `prepare` pays it (the live loop calls it before its first period), else the
first adaptive step does. Why and what it buys: docs/modules.md, controller.step.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import os
from collections.abc import Iterator, Sequence
from types import ModuleType

import numpy as np

from controller.update_law import weight_bias_update

ENV_VAR = "RCM_CONSOLE_KERNELS"
CHOICES = ("auto", "numba", "numpy")
COMPILED_MODULE = "controller.kernels_numba"

log = logging.getLogger(__name__)

_choice: str | None = None  # None: ENV_VAR's, read at the first use
_resolved: list[ModuleType | None] = []  # [the compiled module or None], once resolved


def numpy_features(q_mm: np.ndarray, axes_mm: np.ndarray, scale: float) -> np.ndarray:
    """S(q), shape (p^5,), for five joints whose p centre coordinates are axes_mm's rows
    (5, p); scale = -1 / sigma^2."""
    distance = q_mm[:, None] - axes_mm
    factors = np.exp(distance * distance * scale)
    # The p^2 head e0 e1 and the p^3 tail e2 (e3 e4), then one p^5 product, each by
    # broadcasting (no ravels, no unpacking into rows). The grouping (e0 e1)(e2 (e3 e4))
    # rounds unlike controller.rbf's general e0 (e1 (e2 (e3 e4))); it is the one the
    # golden runs hold.
    head = factors[0, :, None] * factors[1]
    tail = factors[2, :, None, None] * (factors[3, :, None] * factors[4])
    return (head[:, :, None, None, None] * tail).ravel()


def kappa(weights: np.ndarray, bias: np.ndarray, features: np.ndarray) -> np.ndarray:
    """kappa(q) = W S(q) + b, shape (5, 2), mm/rad.

    weights: (5, 2, k); bias: (5, 2); features: S(q), (k,).
    """
    # As one (10, k) matrix-vector product: cheaper than a stack of ten (1, k) ones.
    rows = weights.reshape(-1, features.shape[0])
    return (rows @ features).reshape(bias.shape) + bias


def numpy_kappa_at(q_mm: np.ndarray, axes_mm: np.ndarray, scale: float,
                   weights: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """kappa = W S(q) + b at q (numpy_features's q_mm, axes_mm, scale)."""
    return kappa(weights, bias, numpy_features(q_mm, axes_mm, scale))


def numpy_learned(q_mm: np.ndarray, axes_mm: np.ndarray, scale: float,
                  weights: np.ndarray, bias: np.ndarray, tau_xyz_mN: Sequence[float],
                  jac_translation: Sequence[Sequence[float]],
                  thetadot_rad_s: Sequence[float], step_s: float,
                  gain_mm_per_mN_rad2: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A learning step of Eq. 23 at q: (W', b', kappa) with W' = W + Delta W and
    b' = b + Delta b (new arrays) and kappa = W' S(q) + b'.

    q_mm, axes_mm, scale: as numpy_features; the rest: update_law.weight_bias_update's.
    """
    features = numpy_features(q_mm, axes_mm, scale)
    updated, d_bias = weight_bias_update(tau_xyz_mN, jac_translation, features,
                                         thetadot_rad_s, step_s, gain_mm_per_mN_rad2)
    updated += weights
    updated_bias = bias + d_bias
    return updated, updated_bias, kappa(updated, updated_bias, features)


def features(q_mm: np.ndarray, axes_mm: np.ndarray, scale: float) -> np.ndarray:
    """numpy_features, compiled when the choice allows and the arrays are float64 and
    contiguous."""
    module = compiled()
    if module is not None:
        try:
            return module.features(q_mm, axes_mm, scale)
        except TypeError:  # no compiled signature for these arrays
            pass
    return numpy_features(q_mm, axes_mm, scale)


def kappa_at(q_mm: np.ndarray, axes_mm: np.ndarray, scale: float, weights: np.ndarray,
             bias: np.ndarray) -> np.ndarray:
    """numpy_kappa_at, compiled (S(q) and one read of W) when the choice allows and the
    arrays are float64 and contiguous."""
    module = compiled()
    if module is not None:
        try:
            return module.kappa_at(q_mm, axes_mm, scale, weights, bias)
        except TypeError:  # no compiled signature for these arrays
            pass
    return numpy_kappa_at(q_mm, axes_mm, scale, weights, bias)


def learned(q_mm: np.ndarray, axes_mm: np.ndarray, scale: float, weights: np.ndarray,
            bias: np.ndarray, tau_xyz_mN: tuple[float, float, float],
            jac_translation: tuple[tuple[float, ...], ...],
            thetadot_rad_s: tuple[float, float], step_s: float,
            gain_mm_per_mN_rad2: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """numpy_learned, compiled (one pass over W) when the choice allows, the arrays are
    float64 and contiguous and the vectors tuples of floats."""
    module = compiled()
    if module is not None:
        try:
            return module.learned(q_mm, axes_mm, scale, weights, bias, tau_xyz_mN,
                                  jac_translation, thetadot_rad_s, step_s,
                                  gain_mm_per_mN_rad2)
        except TypeError:  # no compiled signature for these arguments
            pass
    return numpy_learned(q_mm, axes_mm, scale, weights, bias, tau_xyz_mN, jac_translation,
                         thetadot_rad_s, step_s, gain_mm_per_mN_rad2)


def use(choice: str) -> None:
    """Switch to `choice` (one of CHOICES) for this process, from the next step on."""
    global _choice
    _check(choice, "kernels")
    _choice = choice
    _resolved.clear()


@contextlib.contextmanager
def using(choice: str) -> Iterator[str]:
    """`use(choice)` within the block (it gives what runs: `active()`), then the choice
    before it again."""
    global _choice
    before = _choice, list(_resolved)
    use(choice)
    try:
        yield active()
    finally:
        _choice, _resolved[:] = before


def compiled() -> ModuleType | None:
    """The compiled functions' module, or None when numpy's path is to run."""
    if not _resolved:
        _resolve(_choice if _choice is not None else os.environ.get(ENV_VAR, "auto"))
    return _resolved[0]


def active() -> str:
    """"numba" or "numpy": what the learning step runs on now."""
    return "numpy" if compiled() is None else "numba"


def prepare() -> str:
    """Load what the step will use (numba's import and compilation) now; say which."""
    return active()


def _check(choice: str, name: str) -> None:
    if choice not in CHOICES:
        raise ValueError(f"{name} must be one of {', '.join(CHOICES)}, got {choice!r}")


def _resolve(choice: str) -> None:
    _check(choice, ENV_VAR)
    module = None
    if choice != "numpy":
        try:
            module = importlib.import_module(COMPILED_MODULE)
            agrees = _agrees(module)
        except Exception as exc:  # not installed, or numba could not compile or cache
            if choice == "numba":
                raise RuntimeError(f"{ENV_VAR}=numba, but the compiled kernels cannot be "
                                   f"loaded ({type(exc).__name__}: {exc}); install the "
                                   "fast extra (pip install -e '.[fast]')") from exc
            if not isinstance(exc, ImportError):
                log.warning("the compiled kernels cannot be loaded (%s: %s): the learning "
                            "step runs on numpy", type(exc).__name__, exc)
            module, agrees = None, True
        if not agrees:
            if choice == "numba":
                raise RuntimeError("the compiled kernels' numbers differ from numpy's on "
                                   f"this machine: use {ENV_VAR}=numpy")
            log.warning("the compiled kernels' numbers differ from numpy's on this machine "
                        "(numpy's own exp, or another BLAS kernel?): the learning step "
                        "runs on numpy")
            module = None
    _resolved[:] = [module]


def _agrees(module: ModuleType) -> bool:
    """Whether the compiled functions give numpy's bits on pseudo-random cases: numpy's
    float64 exp on a CPU with AVX-512 is its own, not the C library's, and another BLAS
    (or OpenBLAS's kernel for another CPU) sums kappa's products in another order."""
    rng = np.random.default_rng(20261218)
    for p in (2, 3, 5, 6):  # k mod 4 = 0, 3, 1, 0; 1, 1, 2 and 4 blocks of NBMAX
        axes = np.stack([np.linspace(-12.0, 12.0, p)] * 5)
        scale = -1.0 / 15.2**2
        weights = rng.normal(size=(5, 2, p**5))
        bias = rng.normal(size=(5, 2))
        for q_mm in rng.uniform(-12.0, 12.0, size=(4, 5)):
            at_q = (q_mm, axes, scale, weights, bias)
            if (module.features(q_mm, axes, scale).tobytes()
                    != numpy_features(q_mm, axes, scale).tobytes()
                    or module.kappa_at(*at_q).tobytes() != numpy_kappa_at(*at_q).tobytes()):
                return False
            tau = tuple(rng.normal(0.0, 100.0, 3).tolist())
            jac = tuple(tuple(row) for row in rng.normal(size=(3, 5)).tolist())
            rates = tuple(rng.normal(0.0, 0.1, 2).tolist())
            arguments = (q_mm, axes, scale, weights, bias, tau, jac, rates, 0.001, 2e-4)
            if any(a.tobytes() != b.tobytes() for a, b in zip(
                    module.learned(*arguments), numpy_learned(*arguments), strict=True)):
                return False
    return True
