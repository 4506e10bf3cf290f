"""Saved training progress carries the identity of its training, and is refused by another."""

import logging
import threading

import pytest
from helpers import make_runs

from hpo_nowcast.config import DataConfig, ModelConfig, RunConfig, TrainingConfig
from hpo_nowcast.data.windows import prepare_data
from hpo_nowcast.errors import CheckpointError
from hpo_nowcast.models.training import train
from hpo_nowcast.models.training_state import (
    load_training_state,
    save_training_state,
    training_identity,
)
from hpo_nowcast.paths import replace_atomically
from hpo_nowcast.study.definitions import BUDGETS

CONFIG = RunConfig(
    data=DataConfig(rate_hz=10.0, encoder_steps=8, decoder_steps=5, train_stride=4),
    model=ModelConfig(cell="gru", hidden_units=6, dropout=0.1),
    training=TrainingConfig(batch_size=64, max_epochs=2, patience=5, threads=1),
)


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    data = prepare_data(CONFIG.data, make_runs())
    path = tmp_path_factory.mktemp("state") / "progress.safetensors"
    save_training_state(path, train(CONFIG, data, progress=False).state)
    return path, data


def test_a_state_continues_only_the_training_that_saved_it(saved, caplog):
    path, data = saved
    mine = training_identity(CONFIG, data)
    assert load_training_state(path, identity=mine).identity == mine
    # What may change between calls does not: a ladder's rung raises max_epochs.
    more = CONFIG.replace("training", max_epochs=40, threads=2, accelerator="auto")
    assert training_identity(more, data) == mine
    other = CONFIG.replace("model", hidden_units=8)
    with pytest.raises(CheckpointError, match=r"progress\.safetensors: saved by another training"):
        load_training_state(path, identity=training_identity(other, data))
    reseeded = CONFIG.replace("training", seed=1)
    assert training_identity(reseeded, data) != mine
    other_data = prepare_data(CONFIG.data, make_runs(seed=1))
    assert training_identity(CONFIG, other_data) != mine
    # A state saved before states carried an identity is read, with a line saying so.
    state = load_training_state(path)
    state.identity = None
    save_training_state(path.with_name("old.safetensors"), state)
    with caplog.at_level(logging.INFO):
        load_training_state(path.with_name("old.safetensors"), identity=mine)
    assert "saved before training states carried their identity" in caplog.text


def test_a_paper_budget_progress_is_no_quick_refits(saved):
    """The refit of a study cut off at the paper budget, then run at the quick one: the
    paper budget's progress is not the quick refit's."""
    path, data = saved
    paper, quick = BUDGETS["paper"].apply(CONFIG), BUDGETS["quick"].apply(CONFIG)
    assert training_identity(paper, data) != training_identity(quick, data)  # patience


def test_two_writers_of_one_file_each_write_their_own_temporary(tmp_path):
    """Two processes (here threads) write one file at the same moment: each writes a
    temporary of its own, so neither renames the other's half-written file."""
    target, errors, both_writing = tmp_path / "shared.json", [], threading.Barrier(2)

    def writer(text):
        def write(temporary):
            with temporary.open("w") as handle:
                handle.write(text[:10])
                handle.flush()
                both_writing.wait(timeout=10)  # both temporaries open and half written
                handle.write(text[10:])

        try:
            replace_atomically(target, write)
        except Exception as error:  # a shared temporary: one renamed the other's away
            errors.append(error)

    threads = [threading.Thread(target=writer, args=(c * 5000,)) for c in "ab"]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not errors and target.read_text() in ("a" * 5000, "b" * 5000)
    assert not list(tmp_path.glob("*.tmp"))
