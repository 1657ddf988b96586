"""controller.kernels: the compiled features, kappa and learning step give numpy's
numbers bit for bit (grids whose k = p^5 takes each of OpenBLAS's block and tail
paths), and the switch falls back to numpy when numba is missing, when its numbers
differ, or for arguments it has no compiled signature for."""

import importlib
import logging
import os
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from controller import kernels
from controller.scenario import load_scenario
from controller.simulation import run_scenario

SCALE = -1.0 / 15.2**2


def _case(rng: np.random.Generator, p: int) -> tuple:
    """numpy_learned's arguments, pseudo-random, on a p^5 grid over +-12 mm."""
    axes = np.stack([np.linspace(-12.0, 12.0, p)] * 5)
    axes.flags.writeable = False  # as RbfApproximator holds them
    return (rng.uniform(-12.0, 12.0, 5), axes, SCALE, rng.normal(size=(5, 2, p**5)) * 1e-3,
            rng.normal(size=(5, 2)) * 1e-3, tuple(rng.normal(0.0, 300.0, 3).tolist()),
            tuple(tuple(row) for row in rng.normal(size=(3, 5)).tolist()),
            tuple(rng.normal(0.0, 0.05, 2).tolist()), 0.001, 2e-4)


@pytest.fixture
def compiled():
    """The compiled module itself (the switch checks it against numpy before using it)."""
    return importlib.import_module(kernels.COMPILED_MODULE)


# k = 32, 243, 1024, 3125, 7776: k mod 4 = 0, 3, 0, 1, 0, and 1 to 4 blocks of NBMAX.
@pytest.mark.parametrize("p", [2, 3, 4, 5, 6])
def test_compiled_features_kappa_and_learning_step_are_numpys_bit_for_bit(compiled, p: int
                                                                     ) -> None:
    rng = np.random.default_rng(p)
    for _ in range(20):
        arguments = _case(rng, p)
        q_mm, axes, scale = arguments[:3]
        assert (compiled.features(q_mm, axes, scale).tobytes()
                == kernels.numpy_features(q_mm, axes, scale).tobytes())
        at_q = (*arguments[:5],)
        assert compiled.kappa_at(*at_q).tobytes() == kernels.numpy_kappa_at(*at_q).tobytes()
        now, expected = compiled.learned(*arguments), kernels.numpy_learned(*arguments)
        for name, a, b in zip(("weights", "bias", "kappa"), now, expected, strict=True):
            assert a.shape == b.shape and a.tobytes() == b.tobytes(), name


def test_learning_step_keeps_its_input_state(compiled) -> None:
    arguments = _case(np.random.default_rng(1), 5)
    weights, bias = arguments[3].copy(), arguments[4].copy()
    compiled.learned(*arguments)
    assert np.array_equal(arguments[3], weights) and np.array_equal(arguments[4], bias)


def test_the_twin_runs_its_adaptive_steps_compiled(monkeypatch: pytest.MonkeyPatch) -> None:
    def refused(*args: object) -> None:
        raise AssertionError("numpy's path ran")

    with kernels.using("numba"):
        monkeypatch.setattr(kernels, "numpy_features", refused)
        monkeypatch.setattr(kernels, "numpy_learned", refused)
        monkeypatch.setattr(kernels, "numpy_kappa_at", refused)
        samples = run_scenario(load_scenario("phantom-master-slave"), "adaptive")
    assert sum(sample.learning for sample in samples) > 10


def test_arguments_without_a_compiled_signature_take_numpys_path() -> None:
    q_mm, axes, scale, *rest = _case(np.random.default_rng(2), 5)
    strided = np.repeat(q_mm, 2)[::2]  # not contiguous
    listed = (q_mm, axes, scale, *rest[:3], list(rest[3]), *rest[4:])  # jac as a list
    with kernels.using("numba"):
        assert kernels.features(strided, axes, scale).tobytes() == \
            kernels.numpy_features(q_mm, axes, scale).tobytes()
        for a, b in zip(kernels.learned(*listed),
                        kernels.numpy_learned(q_mm, axes, scale, *rest), strict=True):
            assert a.tobytes() == b.tobytes()


def test_the_switch() -> None:
    with kernels.using("numpy") as active:
        assert active == "numpy" and kernels.compiled() is None
        with kernels.using("numba") as inner:
            assert inner == "numba"
        assert kernels.active() == "numpy"  # the choice before it again
    with pytest.raises(ValueError, match="kernels must be one of auto, numba, numpy"):
        kernels.use("fast")


@pytest.mark.parametrize(("value", "printed"), [("numpy", "numpy\n"), ("numba", "numba\n")])
def test_the_environment_variable_chooses(value: str, printed: str) -> None:
    result = subprocess.run(
        [sys.executable, "-c", "from controller import kernels; print(kernels.active())"],
        capture_output=True, text=True, timeout=120, env={**os.environ, kernels.ENV_VAR: value})
    assert result.returncode == 0 and result.stdout == printed, result.stderr


def test_a_bad_environment_variable_is_refused() -> None:
    result = subprocess.run(
        [sys.executable, "-c", "from controller import kernels; kernels.active()"],
        capture_output=True, text=True, timeout=120, env={**os.environ, kernels.ENV_VAR: "fast"})
    assert result.returncode == 1
    assert "RCM_CONSOLE_KERNELS must be one of auto, numba, numpy, got 'fast'" in result.stderr


def test_without_numba_the_step_runs_on_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    # As on a machine without the fast extra: importing numba fails.
    monkeypatch.setitem(sys.modules, "numba", None)
    monkeypatch.delitem(sys.modules, kernels.COMPILED_MODULE, raising=False)
    with kernels.using("auto") as active:
        assert active == "numpy"
    with pytest.raises(RuntimeError, match="fast extra"), kernels.using("numba"):
        pass


def test_compiled_numbers_that_differ_are_not_used(monkeypatch: pytest.MonkeyPatch,
                                                   caplog: pytest.LogCaptureFixture
                                                   ) -> None:
    # As numpy's own AVX-512 exp would: one last bit off.
    off = SimpleNamespace(
        features=lambda *a: np.nextafter(kernels.numpy_features(*a), np.inf),
        learned=kernels.numpy_learned, kappa_at=kernels.numpy_kappa_at)
    monkeypatch.setattr(kernels.importlib, "import_module", lambda name: off)
    with caplog.at_level(logging.WARNING, logger=kernels.__name__), \
            kernels.using("auto") as active:
        assert active == "numpy"
    assert "differ from numpy's" in caplog.text
    with pytest.raises(RuntimeError, match="differ from numpy's"), kernels.using("numba"):
        pass


def test_a_q_of_another_length_is_refused(compiled) -> None:
    q_mm, axes, scale = _case(np.random.default_rng(3), 5)[:3]
    with pytest.raises(ValueError, match="five joints"):
        compiled.features(q_mm[:3], axes, scale)
