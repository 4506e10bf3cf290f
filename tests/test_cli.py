"""The command line end to end: training runs and one-line errors."""

import re
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from helpers import HAKUSAN, write_records_config, write_runs

from hpo_nowcast.cli import main
from hpo_nowcast.models.checkpoint import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]


def test_train_from_a_config_of_user_records(tmp_path, capsys):
    write_runs(tmp_path / "runs")
    config = write_records_config(
        tmp_path / "run.yaml", windows="encoder_seconds: 2.0\n  decoder_seconds: 1.0"
    )
    code = main(
        [
            "train",
            "--cell",
            "lstm",
            "--config",
            str(config),
            "--out",
            str(tmp_path / "out"),
            "--no-progress",
        ]
    )
    out = capsys.readouterr().out
    assert code == 0
    assert "windows 10 -> 5 steps" in out  # 10 Hz records down-sampled to 5 Hz
    assert re.search(r"^\| mean +\|", out, re.M) and "test linear" in out and "s per epoch" in out
    checkpoint = load_checkpoint(tmp_path / "out" / "model.safetensors")
    assert checkpoint.config.model.cell == "lstm" and checkpoint.data["rate_hz"] == 5.0
    assert (tmp_path / "out" / "nrmse.csv").is_file()
    assert main(["train", "--config", str(config), "--out", str(tmp_path / "out")]) == 2
    assert "exists; choose another --out" in capsys.readouterr().err


@pytest.mark.slow
def test_hakusan_end_to_end(tmp_path, capsys):
    """The real ship record: import, column mapping, windows in seconds, training, table."""
    if not HAKUSAN.is_file():
        pytest.skip(f"{HAKUSAN} is not there (the shared data folder beside the checkout)")
    code = main(
        [
            "train",
            "--config",
            str(ROOT / "configs" / "hakusan.yaml"),
            "--max-epochs",
            "15",
            "--out",
            str(tmp_path / "h"),
            "--no-progress",
        ]
    )
    out = capsys.readouterr().out
    assert code == 0, out
    assert "train/validation/test windows 671/211/31" in out
    for variable in ("yaw_rate", "roll", "pitch", "rudder"):
        assert re.search(rf"^\| {variable} +\|", out, re.M), variable
    table = np.genfromtxt(tmp_path / "h" / "nrmse.csv", delimiter=",", skip_header=2)
    assert np.isfinite(table[:, 1:]).all()


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("model: {cell: transformer}\n", "model.cell: 'transformer' is not one of"),
        ("data: {source: records, records: {files: [missing.csv]}}\n", "missing.csv: no such file"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, content, message):
    config = tmp_path / "bad.yaml"
    config.write_text(content)
    result = subprocess.run(
        [sys.executable, "-m", "hpo_nowcast.cli", "train", "--config", str(config)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert result.returncode == 2
    assert message in result.stderr
    assert "Traceback" not in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_generated_csv_records_are_the_embedded_data(tmp_path, capsys):
    """`data generate` writes what users bring; importing it gives the embedded data set."""
    from hpo_nowcast.config import DataConfig, RecordsConfig
    from hpo_nowcast.data.records import load_records

    assert main(["data", "generate", "--out", str(tmp_path / "csv")]) == 0
    assert "run8.csv (53666 samples at 129.2 Hz)" in capsys.readouterr().out
    imported = load_records(
        DataConfig(source="records", records=RecordsConfig(folder=str(tmp_path / "csv")))
    )
    embedded = load_records(DataConfig())
    assert [r.name for r in imported] == [r.name for r in embedded]
    for mine, theirs in zip(imported, embedded, strict=True):
        assert mine.variables == theirs.variables
        np.testing.assert_allclose(mine.values, theirs.values, rtol=1e-6, atol=1e-5)
    assert main(["data", "generate", "--out", str(tmp_path / "csv")]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err


STOPPED_CHILD = textwrap.dedent(
    """
    import signal, sys, time
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # as a shell's `cmd &` leaves it
    from hpo_nowcast import cli
    def long_study(args):
        try:  # "started" inside: a signal right after it still runs the clean-up
            print("started", flush=True)
            time.sleep(120)
        finally:
            print("cleaned up", flush=True)
    cli._COMMANDS["study"] = long_study
    sys.exit(cli.main(["study", "--cell", "gru"]))
    """
)


@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_kill_and_sigint_in_the_background_interrupt_with_clean_up(tmp_path, stop):
    """`kill PID` and SIGINT, even to a process started in the background with SIGINT
    ignored, stop a command as Ctrl-C does: its clean-up runs (a reproduction records its
    seconds) and it exits 130 with the resume hint."""
    child = subprocess.Popen(
        [sys.executable, "-c", STOPPED_CHILD],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    try:
        assert child.stdout.readline().strip() == "started"
        child.send_signal(stop)
        out, err = child.communicate(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
    assert child.returncode == 130
    assert "cleaned up" in out
    assert "interrupted; run the same command again to resume" in err
