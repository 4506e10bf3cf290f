"""Which hyperparameters matter: the importances of a study, and the files attached to it."""

import numpy as np
import optuna
import pandas as pd
import pytest

from hpo_nowcast.study.artifacts import ArtifactStore
from hpo_nowcast.study.importance import importance_table, write_importances


def synthetic_study(storage=None, trials=24):
    """A study whose value depends on the hidden units alone, not on the dropout."""
    study = optuna.create_study(storage=storage, study_name="synthetic")
    distributions = {
        "hidden_units": optuna.distributions.IntDistribution(20, 200, log=True),
        "dropout": optuna.distributions.FloatDistribution(0.1, 0.5),
        "skip": optuna.distributions.CategoricalDistribution(["linear"]),  # one choice
    }
    rng = np.random.default_rng(0)
    for _ in range(trials):
        units, dropout = int(rng.integers(20, 201)), float(rng.uniform(0.1, 0.5))
        study.add_trial(
            optuna.trial.create_trial(
                params={"hidden_units": units, "dropout": dropout, "skip": "linear"},
                distributions=distributions,
                value=(np.log(units) - np.log(60)) ** 2 + 1e-3 * rng.normal(),
            )
        )
    return study


def test_the_parameter_the_loss_depends_on_matters_most_to_both_evaluators():
    table = importance_table(synthetic_study().trials).set_index("parameter")
    assert set(table.index) == {"hidden_units", "dropout"}  # a single choice is no parameter
    for evaluator in ("fanova", "ped_anova"):
        assert table.loc["hidden_units", evaluator] > table.loc["dropout", evaluator]
        assert table[evaluator].sum() == pytest.approx(1.0)
    assert (table["trials"] == 24).all()
    assert importance_table(synthetic_study(trials=3).trials).empty  # too few to say


def test_importances_are_attached_to_the_study_once(tmp_path):
    storage = optuna.storages.RDBStorage(f"sqlite:///{tmp_path}/studies.db")
    study = synthetic_study(storage)
    store = ArtifactStore(str(tmp_path / "artifacts"), tmp_path)
    table, files = write_importances(study.trials, tmp_path / "report", title="synthetic")
    assert [f.name for f in files] == ["importances.csv", "importances.png"]
    assert pd.read_csv(files[0]).equals(table.reset_index(drop=True))
    assert files[1].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for _ in range(2):  # evaluating again replaces, attaches nothing twice
        for path in files:
            store.put(path, attach_to=study)
    loaded = optuna.load_study(study_name="synthetic", storage=storage)
    metas = optuna.artifacts.get_all_artifact_meta(loaded)
    assert sorted(m.filename for m in metas) == ["importances.csv", "importances.png"]
    back = tmp_path / "back.csv"
    csv = next(m for m in metas if m.filename == "importances.csv")
    optuna.artifacts.download_artifact(
        artifact_store=store.backend, file_path=str(back), artifact_id=csv.artifact_id
    )
    assert back.read_bytes() == files[0].read_bytes()
