from pathlib import Path

import pytest

from hpo_nowcast.config import (
    EMBEDDED_RATE_HZ,
    DataConfig,
    RunConfig,
    config_from_dict,
    load_config,
)
from hpo_nowcast.errors import ConfigError

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_embedded_example_is_the_default():
    config = load_config(CONFIGS / "embedded.yaml")
    assert config.model == RunConfig().model
    assert config.training == RunConfig().training
    assert config.data.encoder_length == 25 and config.data.decoder_length == 30
    assert config.data.rate_hz == EMBEDDED_RATE_HZ  # exactly: the same samples as no --config


def test_the_20_s_config_spans_the_papers_stated_horizon():
    data = load_config(CONFIGS / "embedded-20s.yaml").data
    assert (data.encoder_length, data.decoder_length) == (25, 30)
    assert 25 / data.rate_hz == pytest.approx(17.4, abs=0.1)  # "about 18 s of observation"
    assert 30 / data.rate_hz == pytest.approx(20.9, abs=0.1)  # "approximately 20 s ahead"


def test_the_20_s_config_trains_and_leaves_test_windows():
    from hpo_nowcast.data.windows import prepare_data
    from hpo_nowcast.models.training import train

    config = load_config(CONFIGS / "embedded-20s.yaml")
    config = config.replace("model", hidden_units=8).replace("training", max_epochs=1)
    data = prepare_data(config.data)
    assert [s.run for s in data.test.segments] == ["run8"] and len(data.test) > 500
    result = train(config, data, progress=False)
    assert result.epochs == 1 and result.best_val_loss > 0
    same_split = load_config(CONFIGS / "embedded-runs.yaml").data.split
    assert same_split == config.data.split  # the 3.5 s horizon on the same split


def test_hakusan_example_windows_in_seconds():
    config = load_config(CONFIGS / "hakusan.yaml")
    assert config.data.rate_hz == 1.0
    assert (config.data.encoder_length, config.data.decoder_length) == (20, 10)
    assert Path(config.data.records.files[0]).name == "hakusan.csv"
    assert config.data.records.columns["Rolling"] == "roll"


def test_seconds_become_steps_at_the_model_rate():
    data = DataConfig(rate_hz=8.6, encoder_seconds=18.0, decoder_seconds=20.0)
    assert data.encoder_length == round(18.0 * 8.6)
    assert data.decoder_length == round(20.0 * 8.6)


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        ({"data": {"encodr_steps": 3}}, "unknown key 'data.encodr_steps'"),
        ({"model": {"cell": "transformer"}}, "model.cell: 'transformer' is not one of"),
        ({"model": {"hidden_units": "many"}}, "model.hidden_units: expected an integer"),
        ({"model": {"dropout": 1.5}}, "model.dropout: must be in [0, 1)"),
        ({"data": {"encoder_steps": 5, "encoder_seconds": 2.0}}, "not both"),
        ({"data": {"split": {"fractions": [0.5, 0.5]}}}, "expected 3 items"),
        ({"data": {"source": "records"}}, "data.records: required"),
        ({"training": {"patience": 0}}, "training.patience: must be at least 1"),
        ({"data": {"split": {"mode": "runs", "train_runs": [1]}}}, "needs train_runs"),
    ],
)
def test_bad_values_name_their_key(raw, message):
    with pytest.raises(ConfigError) as info:
        config_from_dict(raw, source="my.yaml")
    assert str(info.value).startswith("my.yaml: ")
    assert message in str(info.value)


def test_round_trip_through_a_plain_dict():
    config = load_config(CONFIGS / "hakusan.yaml")
    assert config_from_dict(config.to_dict()) == config


def test_missing_and_broken_files(tmp_path):
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "absent.yaml")
    broken = tmp_path / "broken.yaml"
    broken.write_text("data: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(broken)
