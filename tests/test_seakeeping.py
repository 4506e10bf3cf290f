"""Tests of the physics-based 5415M surrogate (hpo_nowcast.data.seakeeping)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from hpo_nowcast.data import seakeeping as sk

CONFIG = sk.SurrogateConfig()
RATE_TOL = 1e-9  # deg/s: float round-off on the rate-limited rudder step
#: The default (the paper's) condition's 8 runs, pinned before conditions existed.
PAPER_DIGEST = "e9885100a4a3e7a0"


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("surrogate_cache")


@pytest.fixture(scope="module")
def runs(cache_dir: Path) -> list[np.ndarray]:
    return sk.generate(CONFIG, cache_dir=cache_dir)


@pytest.fixture(scope="module")
def table(runs: list[np.ndarray]):
    return sk.statistics_table(runs, CONFIG.rate_hz)


def _col(runs: list[np.ndarray], name: str) -> list[np.ndarray]:
    return [r[:, sk.VARIABLES.index(name)] for r in runs]


def _slowest_encounter_period() -> float:
    u = CONFIG.hull.speed_m_s
    cos_mu = math.cos(math.radians(CONFIG.sea.heading_deg))
    return 2.0 * math.pi / (sk.GRAVITY / (4.0 * u * cos_mu))


def test_variables_and_units() -> None:
    assert sk.VARIABLES == (
        "wave",
        "surge",
        "sway",
        "heave",
        "roll",
        "pitch",
        "yaw",
        "rudder",
        "ip3",
        "ip5",
    )
    assert set(sk.UNITS) == set(sk.VARIABLES)
    assert sk.UNITS["roll"] == "deg" and sk.UNITS["ip3"] == "m"
    assert sk.GENERATOR_RATE_HZ == 129.2 == CONFIG.rate_hz


def test_shape_duration_and_rate(runs: list[np.ndarray]) -> None:
    assert len(runs) == CONFIG.n_runs == 8
    for run in runs:
        assert run.shape == (CONFIG.samples_per_run, len(sk.VARIABLES))
        assert run.dtype == np.float64
    total_s = sum(len(r) for r in runs) / CONFIG.rate_hz
    assert abs(total_s - 3323.0) <= CONFIG.n_runs / CONFIG.rate_hz


def test_finite(runs: list[np.ndarray]) -> None:
    assert all(np.isfinite(r).all() for r in runs)


def test_deterministic_and_runs_differ(runs: list[np.ndarray]) -> None:
    short = dataclasses.replace(CONFIG, total_duration_s=CONFIG.n_runs * 20.0)
    a, b = sk.simulate_run(short, 1), sk.simulate_run(short, 1)
    np.testing.assert_array_equal(a, b)
    # a shorter run is a prefix of the long one: same random draw, same integration
    np.testing.assert_allclose(a, runs[1][: len(a)], rtol=1e-9, atol=1e-9)
    assert not np.allclose(runs[0], runs[1])
    other_seed = sk.simulate_run(dataclasses.replace(short, seed=CONFIG.seed + 1), 1)
    assert not np.allclose(a, other_seed)


def test_cache_hit_and_miss(runs: list[np.ndarray], cache_dir: Path) -> None:
    files = sorted(cache_dir.glob("*.npz"))
    assert len(files) == 1 and sk.SURROGATE_VERSION in files[0].name
    assert not list(cache_dir.glob("*.tmp"))
    again = sk.generate(CONFIG, cache_dir=cache_dir)
    for x, y in zip(runs, again, strict=True):
        np.testing.assert_array_equal(x, y)
    changed = dataclasses.replace(CONFIG, n_runs=2, total_duration_s=10.0)
    assert sk.config_hash(changed) != sk.config_hash(CONFIG)
    small = sk.generate(changed, cache_dir=cache_dir)
    assert len(small) == 2 and len(sorted(cache_dir.glob("*.npz"))) == 2


def _cache_folder_of_a_worker(queue) -> None:
    queue.put(str(sk.cache_folder()))


def test_hpo_nowcast_cache_moves_the_cache_through_the_entry_layer_and_into_workers(
    tmp_path: Path,
) -> None:
    """Only the entry layer reads $HPO_NOWCAST_CACHE; generate() and spawned workers (the
    study's and refit's) then cache there."""
    from hpo_nowcast.arguments import parse_command_line
    from hpo_nowcast.study.processes import SPAWN, start, wait

    folder = tmp_path / "cache"
    try:
        parse_command_line(["data", "stats"], environment={})
        assert sk.cache_folder() == sk.DEFAULT_CACHE
        parse_command_line(["data", "stats"], environment={"HPO_NOWCAST_CACHE": str(folder)})
        assert sk.cache_folder() == folder
        sk.generate(dataclasses.replace(CONFIG, n_runs=1, total_duration_s=5.0))
        assert len(list(folder.glob("*.npz"))) == 1
        queue = SPAWN.Queue()
        assert wait(start(_cache_folder_of_a_worker, [(queue,)])) == [0]
        assert queue.get(timeout=60) == str(folder)
    finally:
        sk.use_cache_folder(None)


def test_roll_near_resonance_not_wave_peak(table) -> None:
    t_roll = sk.natural_roll_period_s(CONFIG.hull)
    assert 11.0 < t_roll < 14.0
    period = table.loc["roll", "dominant_period_s"]
    assert 0.85 * t_roll <= period <= 1.15 * _slowest_encounter_period()
    assert period > 1.15 * CONFIG.sea.tp_s


def test_wave_probe_std(runs: list[np.ndarray]) -> None:
    std = np.concatenate(_col(runs, "wave")).std()
    assert abs(std - CONFIG.sea.hs_m / 4.0) <= 0.15 * CONFIG.sea.hs_m / 4.0


def test_immersion_probes_intermittent(runs: list[np.ndarray]) -> None:
    for name in ("ip3", "ip5"):
        for series in _col(runs, name):
            assert series.min() >= 0.0
            wet = float(np.mean(series > 0.0))
            assert 0.01 < wet < 0.5, (name, wet)


def test_rudder_limits(runs: list[np.ndarray], table) -> None:
    ap = CONFIG.autopilot
    for series in _col(runs, "rudder"):
        assert np.abs(series).max() <= ap.max_angle_deg + 1e-9
        assert (np.abs(np.diff(series)) * CONFIG.rate_hz).max() <= ap.max_rate_deg_s + RATE_TOL
    assert table.loc["rudder", "rate_limited_fraction"] > 0.0
    assert 0.0 <= table.loc["rudder", "saturated_fraction"] < 0.05


def test_encounter_frequency() -> None:
    u, heading = CONFIG.hull.speed_m_s, CONFIG.sea.heading_deg
    omega = np.linspace(0.05, 3.0, 20001)
    we = sk.encounter_frequency(omega, u, heading)
    cos_mu = math.cos(math.radians(heading))
    assert we.max() == pytest.approx(sk.GRAVITY / (4.0 * u * cos_mu), rel=1e-6)
    assert np.all(we[omega > sk.GRAVITY / (u * cos_mu) + 1e-6] < 0.0)
    head = sk.encounter_frequency(omega, u, 180.0)
    assert np.all(head > omega)


def test_statistics_table(table) -> None:
    assert list(table.index) == list(sk.VARIABLES)
    assert table.loc["heave", "unit"] == "m"
    assert np.isnan(table.loc["roll", "wet_fraction"])
    assert 0.0 < table.loc["ip3", "wet_fraction"] < 0.5
    assert np.isnan(table.loc["wave", "rate_limited_fraction"])


def surrogate_digest(runs: list[np.ndarray]) -> str:
    """sha256 of the runs at 6 decimals (a micrometre, a micro-degree): the last bits of
    numpy's vector kernels differ between CPUs (AVX-512 or AVX2), the data do not."""
    import hashlib

    digest = hashlib.sha256()
    for run in runs:
        digest.update((np.round(run, 6) + 0.0).tobytes())  # + 0.0: no negative zeros
    return digest.hexdigest()[:16]


def test_the_paper_condition_generates_the_same_runs_as_ever() -> None:
    """Every committed result was measured on these runs: the generator, the conditions and
    the random streams of directions and noise must leave the default's draws alone."""
    runs = [sk.simulate_run(CONFIG, i) for i in range(CONFIG.n_runs)]
    assert surrogate_digest(runs) == PAPER_DIGEST
