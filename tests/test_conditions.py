"""Named sea conditions (hpo_nowcast.data.conditions): what ships, what they generate, and
that the paper's condition stays the data every committed result was measured on."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from hpo_nowcast.config import (
    EMBEDDED_RATE_HZ,
    ConfigError,
    RunConfig,
    config_from_dict,
    load_config,
)
from hpo_nowcast.data import seakeeping as sk
from hpo_nowcast.data.conditions import load_condition, packaged_conditions
from hpo_nowcast.data.records import load_records

SHIPPED = {
    "paper",
    "short-crested",
    "head-seas",
    "beam-seas",
    "bow-quartering",
    "sea-state-5",
    "noisy-sensors",
}


def short(config: sk.SurrogateConfig, seconds: float = 60.0) -> sk.SurrogateConfig:
    return dataclasses.replace(config, total_duration_s=config.n_runs * seconds)


def test_the_conditions_ship_and_the_paper_s_is_the_default_surrogate():
    assert SHIPPED <= set(packaged_conditions())
    assert load_condition("paper").surrogate() == sk.SurrogateConfig()
    assert load_condition(None) == load_condition("paper")
    for name in SHIPPED:
        condition = load_condition(name)
        assert condition.name == name and condition.description
        run = sk.simulate_run(short(condition.surrogate(), 20.0), 0)
        assert np.isfinite(run).all() and run.shape[1] == len(sk.VARIABLES)
    assert load_condition("head-seas").surrogate().sea.heading_deg == 180.0
    assert load_condition("short-crested").spreading_s == 15.0
    assert load_condition("sea-state-5").hs_m < 4.0


def test_a_bad_condition_names_its_file_and_key(tmp_path):
    with pytest.raises(ConfigError, match="no such sea condition.*head-seas"):
        load_condition("no-such-sea")
    bad = tmp_path / "bad.yaml"
    bad.write_text("hs_m: 7\nswell: 2\n")
    with pytest.raises(ConfigError, match="bad.yaml: unknown key 'swell'"):
        load_condition(bad)
    bad.write_text("spreading: wide\n")
    with pytest.raises(ConfigError, match="spreading: a cos-2s exponent"):
        load_condition(bad)
    bad.write_text("noise: {speed: {white: 1}}\n")
    with pytest.raises(ConfigError, match="noise.speed: not a channel"):
        load_condition(bad)
    bad.write_text("froude: 0.3\nspeed_kn: 20\n")
    with pytest.raises(ConfigError, match="froude or speed_kn"):
        load_condition(bad)
    knots = tmp_path / "knots.yaml"
    knots.write_text("speed_kn: 30\n")
    froude = load_condition(knots).surrogate().hull.froude
    assert froude == pytest.approx(30 * 1852 / 3600 / math.sqrt(sk.GRAVITY * 142.0))


def test_the_long_crested_limit_is_today_s_sea():
    """s -> infinity: every component's direction tends to the mean heading, and the
    short-crested generator tends to the long-crested runs series by series (the same draws
    of frequencies and phases), the gap shrinking as the spread (1 / sqrt(s))."""
    paper = short(sk.SurrogateConfig(), 60.0)
    long_crested = sk.simulate_run(paper, 3)
    scale = long_crested.std(axis=0) + 1e-12

    def gap(s: float) -> float:
        spread = dataclasses.replace(paper, sea=dataclasses.replace(paper.sea, spreading_s=s))
        return float((np.abs(sk.simulate_run(spread, 3) - long_crested).max(axis=0) / scale).max())

    narrow = dataclasses.replace(paper, sea=dataclasses.replace(paper.sea, spreading_s=1e16))
    assert np.ptp(sk.wave_components(narrow, 3).heading_deg) < 1e-5
    gaps = [gap(s) for s in (15.0, 1e8, 1e12, 1e16)]
    assert gaps[0] > 0.1 and gaps[-1] < 1e-4  # of each channel's standard deviation
    assert all(later < earlier / 10 for earlier, later in zip(gaps[:-1], gaps[1:], strict=True))


def test_a_short_crested_sea_keeps_its_energy_and_spreads_as_cos_2s():
    condition = load_condition("short-crested").surrogate()
    for run in range(3):
        waves = sk.wave_components(condition, run)
        m0 = 0.5 * np.sum(waves.amplitude**2)  # over every frequency and direction
        assert 4.0 * math.sqrt(m0) == pytest.approx(condition.sea.hs_m, rel=1e-12)
        theta = np.radians(waves.heading_deg - condition.sea.heading_deg)
        s = condition.sea.spreading_s
        assert np.mean(np.cos(theta)) == pytest.approx(s / (s + 1), abs=0.005)
        assert abs(np.mean(theta)) < 0.01
    # the same frequencies and phases as the long-crested sea: only directions are added
    long = sk.wave_components(
        dataclasses.replace(condition, sea=dataclasses.replace(condition.sea, spreading_s=None)), 0
    )
    np.testing.assert_array_equal(long.omega, sk.wave_components(condition, 0).omega)


def test_head_seas_are_symmetric_until_they_are_short_crested():
    head = load_condition("head-seas").surrogate()
    run = sk.simulate_run(short(head), 0)
    for name in ("sway", "roll", "yaw", "rudder"):
        assert np.abs(run[:, sk.VARIABLES.index(name)]).max() < 1e-9
    spread = dataclasses.replace(head, sea=dataclasses.replace(head.sea, spreading_s=15.0))
    roll = sk.simulate_run(short(spread), 0)[:, sk.VARIABLES.index("roll")]
    assert roll.std() > 0.1  # degrees: oblique components roll the ship


def test_sensor_noise_reaches_only_the_recorded_channels_from_its_own_stream():
    paper = short(sk.SurrogateConfig(), 120.0)
    noisy = dataclasses.replace(
        paper,
        noise=(
            sk.SensorNoise("roll", white=0.1, drift=0.05, drift_time_s=30.0),
            sk.SensorNoise("ip3", white=0.02),
        ),
    )
    clean, recorded = sk.simulate_run(paper, 1), sk.simulate_run(noisy, 1)
    others = [j for j, v in enumerate(sk.VARIABLES) if v not in ("roll", "ip3")]
    np.testing.assert_array_equal(recorded[:, others], clean[:, others])
    roll = sk.VARIABLES.index("roll")
    added = recorded[:, roll] - clean[:, roll]
    assert added.std() == pytest.approx(math.hypot(0.1, 0.05), rel=0.2)
    ip3 = sk.VARIABLES.index("ip3")
    dry = clean[:, ip3] == 0
    assert dry.any() and (recorded[dry, ip3] == 0).all() and (recorded[:, ip3] >= 0).all()
    assert not np.array_equal(recorded[~dry, ip3], clean[~dry, ip3])


def test_a_run_config_names_its_condition_and_the_paper_s_hashes_as_before(tmp_path):
    assert "condition" not in RunConfig().to_dict()["data"]
    named = config_from_dict({"data": {"condition": "paper"}})
    assert named == RunConfig() and named.to_dict() == RunConfig().to_dict()
    head = config_from_dict({"data": {"condition": "head-seas"}})
    assert head.to_dict()["data"]["condition"] == "head-seas"
    assert config_from_dict(head.to_dict()) == head
    with pytest.raises(ConfigError, match="data.condition: only with data.source: embedded"):
        config_from_dict(
            {"data": {"source": "records", "records": {"folder": "x"}, "condition": "head-seas"}}
        )
    (tmp_path / "seas").mkdir()
    (tmp_path / "seas" / "mine.yaml").write_text("heading_deg: 200\n")
    (tmp_path / "run.yaml").write_text("data: {condition: seas/mine.yaml}\n")
    config = load_config(tmp_path / "run.yaml")
    assert config.data.condition == str(tmp_path / "seas" / "mine.yaml")


@pytest.mark.slow
def test_data_generate_writes_a_condition_that_reads_back(tmp_path, capsys):
    from hpo_nowcast.cli import main

    out = tmp_path / "head"
    rate = str(EMBEDDED_RATE_HZ)
    assert (
        main(["data", "generate", "--out", str(out), "--condition", "head-seas", "--rate-hz", rate])
        == 0
    )
    folder = {"source": "records", "records": {"folder": str(out)}}
    records = load_records(config_from_dict({"data": folder}).data)
    assert len(records) == 8
    sway = np.concatenate([r.values[:, r.variables.index("sway")] for r in records])
    assert np.abs(sway).max() < 1e-6  # a long-crested head sea does not sway the ship
    embedded = load_records(config_from_dict({"data": {"condition": "head-seas"}}).data)
    np.testing.assert_allclose(embedded[0].values, records[0].values, rtol=1e-6, atol=1e-6)
    assert main(["data", "stats", "--condition", "short-crested"]) == 0
    assert "cos-2s s=15" in capsys.readouterr().out


def test_several_conditions_pool_their_runs():
    mixed = config_from_dict({"data": {"condition": ["paper", "head-seas"]}})
    assert mixed.data.condition == ("paper", "head-seas")
    assert config_from_dict(mixed.to_dict()) == mixed
    assert config_from_dict({"data": {"condition": ["paper"]}}) == RunConfig()
    with pytest.raises(ConfigError, match="listed twice"):
        config_from_dict({"data": {"condition": ["head-seas", "head-seas"]}})
    records = load_records(mixed.data)
    names = [r.name for r in records]
    assert names[:2] == ["paper-run1", "paper-run2"] and names[-1] == "head-seas-run8"
    sway = [r.values[:, r.variables.index("sway")].std() for r in records]
    assert min(sway[:8]) > 0.1 and max(sway[8:]) < 1e-6  # head seas do not sway the ship
