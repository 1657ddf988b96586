"""Samples survive the fixed-size rows of the loop process's pipe bit for bit."""

import dataclasses
import math

import numpy as np
import pytest

from controller.scenario import load_scenario
from controller.simulation import TWIN_ONLY_FIELDS, Sample, run_scenario
from controller.step import OperatorCommand
from server.runtime.sample_rows import ROW_BYTES, decode_sample, encode_sample


def assert_identical(original: Sample, decoded: Sample) -> None:
    for field in dataclasses.fields(Sample):
        a, b = getattr(original, field.name), getattr(decoded, field.name)
        if isinstance(a, np.ndarray):
            assert b.shape == a.shape and b.dtype == a.dtype, field.name
            assert np.array_equal(a, b, equal_nan=True), field.name
        elif isinstance(a, OperatorCommand):
            assert np.array_equal(a.theta_rad_s, b.theta_rad_s)
            assert a.insertion_mm_s == b.insertion_mm_s
        elif isinstance(a, float) and math.isnan(a):
            assert math.isnan(b), field.name
        else:
            assert type(a) is type(b) and a == b, field.name


def test_twin_samples_round_trip_exactly() -> None:
    samples = [sample for strategy in ("fixed", "adaptive", "airs")
               for sample in run_scenario(load_scenario("phantom-master-slave"), strategy)]
    # Every strategy and module index, pivots present and absent, are exercised.
    assert {s.module for s in samples} == {"idle", "robot-caused", "human-caused", "airs"}
    assert {s.pivot_mm is None for s in samples} == {True, False}
    for sample in samples:
        row = encode_sample(sample)
        assert len(row) == ROW_BYTES
        assert_identical(sample, decode_sample(row))


def test_absent_fields_stay_absent_and_a_real_nan_stays_a_nan() -> None:
    sample = run_scenario(load_scenario("phantom-master-slave"), "adaptive")[30]
    robot = dataclasses.replace(sample, **dict.fromkeys(TWIN_ONLY_FIELDS), pivot_mm=None,
                                tau_norm_mN=math.nan,
                                tau_abc_mN=np.array([np.nan, 1.0, -np.inf]))
    decoded = decode_sample(encode_sample(robot))
    assert_identical(robot, decoded)
    assert decoded.pivot_mm is None and decoded.trocar_mm is None


def test_a_row_of_the_wrong_length_is_refused() -> None:
    row = encode_sample(run_scenario(load_scenario("phantom-master-slave"), "fixed")[0])
    with pytest.raises(ValueError, match="bytes"):
        decode_sample(row[:-8])
