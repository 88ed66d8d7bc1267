"""params.yaml schema: the shipped file passes; each kind of bad value fails naming the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from dexknot.config import ParamsError, load_params, to_yaml
from tests.conftest import REPO_ROOT


def test_shipped_params_file_is_valid() -> None:
    params = load_params(REPO_ROOT / "params.yaml")
    assert params.ingest.on_error in ("fail", "skip")
    assert "ingest:" in to_yaml(params)


def test_overrides_apply_like_dvc_exp_run_set() -> None:
    params = load_params(REPO_ROOT / "params.yaml", ["ingest.workers=1", "synth.deformations=[TF,IF]"])
    assert params.ingest.workers == 1
    assert params.synth.deformations == ["TF", "IF"]


@pytest.mark.parametrize(("override", "key", "words"), [
    ("ingest.bogus=1", "ingest.bogus", "not in"),
    ("ingest.workers=many", "ingest.workers", "could not be converted"),
    ("ingest.workers=-2", "ingest.workers", "below the minimum"),
    ("ingest.on_error=sometimes", "ingest.on_error", "expected one of"),
    ("synth.deformations=[VC,QQ]", "synth.deformations", "'QQ' is not allowed"),
    ("synth.fps=1000.0", "synth.fps", "above the maximum"),
    ("seed=-1", "seed", "below the minimum"),
])
def test_bad_values_name_key_value_and_rule(override: str, key: str, words: str) -> None:
    with pytest.raises(ParamsError) as info:
        load_params(REPO_ROOT / "params.yaml", [override])
    message = str(info.value)
    assert f"{key}:" in message and words in message and "params.yaml" in message


def test_unknown_section_and_missing_file(tmp_path: Path) -> None:
    bad = tmp_path / "params.yaml"
    bad.write_text("seed: 0\nnot_a_stage:\n  x: 1\n")
    with pytest.raises(ParamsError, match="not_a_stage"):
        load_params(bad)
    with pytest.raises(ParamsError, match="not found"):
        load_params(tmp_path / "absent.yaml")


def test_evaluated_and_deployed_policies_must_be_trained() -> None:
    ablation = load_params(REPO_ROOT / "params.yaml", ["trained_methods=[dexknot]", "evaluate.methods=[dexknot]"])
    assert ablation.trained_methods == ["dexknot"]
    with pytest.raises(ParamsError, match=r"evaluate.methods: \['dp3', 'dp'\] are not trained"):
        load_params(REPO_ROOT / "params.yaml", ["trained_methods=[dexknot]"])
    with pytest.raises(ParamsError, match=r"learning_curve.methods: \['dexknot'\] are not trained"):
        load_params(REPO_ROOT / "params.yaml", ["trained_methods=[dp]", "evaluate.methods=[dp,oracle]"])
    with pytest.raises(ParamsError, match="deploy.method: 'dexknot' is not trained"):
        load_params(REPO_ROOT / "params.yaml", ["trained_methods=[dp]", "evaluate.methods=[dp,oracle]",
                                                "learning_curve.methods=[dp]"])
