import logging

import numpy as np
import pytest
import torch
from helpers import make_runs

from hpo_nowcast.config import DataConfig, SplitConfig
from hpo_nowcast.data.records import Record
from hpo_nowcast.data.windows import prepare_data, split_runs
from hpo_nowcast.errors import ConfigError, RecordError


def data_config(**changes):
    return DataConfig(**{"rate_hz": 10.0, "encoder_steps": 8, "decoder_steps": 5, **changes})


def test_scaler_is_fitted_on_training_part_only(runs):
    # Make the test part of every run huge: a scaler fitted on it would see this range.
    for record in runs:
        record.values[-20:, 0] = 100.0
    data = prepare_data(data_config(), runs)
    parts = split_runs(runs, SplitConfig())
    train = np.concatenate([s.values for s in parts["train"]])
    np.testing.assert_allclose(data.scaler.maximum, train.max(axis=0))
    assert data.scaler.maximum[0] < 100.0
    x, _ = data.train.tensors()
    assert float(x.min()) >= -1 - 1e-6 and float(x.max()) <= 1 + 1e-6


def test_no_window_crosses_a_split_or_run_boundary(runs):
    data = prepare_data(data_config(), runs)
    length = 8 + 5
    for name in ("train", "validation", "test"):
        windows = data.part(name)
        bounds = np.cumsum([0] + [len(s.values) for s in windows.segments])
        for start in windows.starts.numpy():
            segment = np.searchsorted(bounds, start, side="right") - 1
            assert start + length <= bounds[segment + 1]
    # Chronological 70/24/6 of 400 samples: 280/96/24 samples, 268/84/12 windows per run.
    assert (len(data.train), len(data.validation), len(data.test)) == (3 * 268, 3 * 84, 3 * 12)


def test_windows_hold_the_right_samples(runs):
    data = prepare_data(data_config(inputs=("a", "b"), targets=("c",)), runs)
    x, y = data.validation[3]
    segment = data.validation.segments[0]
    scaled = data.scaler.transform(segment.values)
    np.testing.assert_allclose(x.numpy(), scaled[3:11, :2], atol=1e-6)
    np.testing.assert_allclose(y.numpy(), scaled[11:16, 2:], atol=1e-6)


def test_split_by_whole_runs(runs):
    with pytest.raises(ConfigError, match="more than one part"):
        SplitConfig(
            mode="runs", train_runs=("run1", "2"), validation_runs=("run3",), test_runs=("run1",)
        )
    split = SplitConfig(
        mode="runs", train_runs=("run1", "2"), validation_runs=("run3",), test_runs=("run9",)
    )
    with pytest.raises(RecordError, match="unknown run 'run9'"):
        split_runs(runs, split)
    runs.append(make_runs(1, seed=5)[0])
    runs[-1] = Record("run4", 10.0, runs[0].variables, runs[-1].values)
    split = SplitConfig(
        mode="runs", train_runs=("run1", "2"), validation_runs=("run3",), test_runs=("4",)
    )
    data = prepare_data(data_config(split=split), runs)
    assert [s.run for s in data.test.segments] == ["run4"]
    assert len(data.train) == 2 * (400 - 13 + 1)


def test_a_run_named_by_index_and_by_name_is_in_one_part_only(runs):
    """ "1" is run1: listing it in training and run1 in test would leak run1 into test."""
    split = SplitConfig(
        mode="runs", train_runs=("1", "run2"), validation_runs=("run3",), test_runs=("run1",)
    )
    with pytest.raises(RecordError, match="'run1' is run run1, already in train_runs"):
        split_runs(runs, split)


def test_constant_variable_is_dropped_with_a_warning(runs, caplog):
    for record in runs:
        record.values[:, 2] = 0.0  # a probe that never got wet
    with caplog.at_level(logging.WARNING):
        data = prepare_data(data_config(), runs)
    assert data.dropped == ("c",)
    assert data.targets == ("a", "b") and data.inputs == ("a", "b")
    assert "dropping c: constant over the training part" in caplog.text
    assert torch.isfinite(data.train.tensors()[0]).all()


def test_all_targets_constant_is_an_error(runs):
    for record in runs:
        record.values[:, 2] = 1.0
    with pytest.raises(RecordError, match="every target variable is constant"):
        prepare_data(data_config(targets=("c",)), runs)


def test_too_short_runs_are_errors(runs):
    short = [Record("tiny", 10.0, ("a",), np.zeros((10, 1)))]
    with pytest.raises(RecordError, match="tiny: 10 samples at 10 Hz, shorter than one window"):
        prepare_data(data_config(), short)
    with pytest.raises(RecordError, match="its test part has 24 samples, fewer than one window"):
        prepare_data(data_config(encoder_steps=20, decoder_steps=10), runs)


def test_training_stride(runs):
    assert len(prepare_data(data_config(train_stride=4), runs).train) == 3 * 67


def test_validation_stride_leaves_the_test_windows_alone(runs):
    full = prepare_data(data_config(), runs)
    strided = prepare_data(data_config(validation_stride=3), runs)
    per_run = len(full.validation) // 3  # three runs of equal length
    assert len(strided.validation) == 3 * -(-per_run // 3)
    assert set(strided.validation.starts.tolist()) < set(full.validation.starts.tolist())
    assert len(strided.test) == len(full.test) and len(strided.train) == len(full.train)
