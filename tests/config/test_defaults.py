"""One place per knob: every code default of the params schema is the value params.yaml ships.

params.yaml lists every knob (it is what users read and edit); the dataclass defaults are what a
library caller gets without a params file. The two must agree, so that a unit test or a script
building ``Params()`` runs what ``dvc repro`` runs.
"""

from __future__ import annotations

from typing import Any, Iterator

import yaml

from dexknot.config import CLOUD_USES, Params, leaves, load_params
from tests.conftest import REPO_ROOT

PARAMS_FILE = REPO_ROOT / "params.yaml"


def _yaml_keys(node: Any, prefix: str = "") -> Iterator[str]:
    for key, value in node.items():
        if isinstance(value, dict) and value:
            yield from _yaml_keys(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}"


def test_code_defaults_equal_params_yaml() -> None:
    shipped, defaults = dict(leaves(load_params(PARAMS_FILE))), dict(leaves(Params()))
    differing = [f"{key}: params.yaml={shipped[key]!r} code={defaults[key]!r}"
                 for key in shipped if shipped[key] != defaults[key]]
    assert not differing, "code defaults differ from params.yaml (set the code default to the file's value):\n" \
                          + "\n".join(differing)


def test_params_yaml_lists_every_knob() -> None:
    written = set(_yaml_keys(yaml.safe_load(PARAMS_FILE.read_text())))
    from_cloud = {f"{use}.{key}" for use in CLOUD_USES for key, _ in leaves(Params().cloud)}
    missing = sorted(key for key, _ in leaves(Params()) if key not in written | from_cloud)
    assert not missing, f"knobs missing from params.yaml (add them with their default): {missing}"


def test_each_cloud_use_holds_only_what_differs_from_cloud() -> None:
    raw = yaml.safe_load(PARAMS_FILE.read_text())
    repeated = []
    for use in CLOUD_USES:
        section, name = use.split(".")
        repeated += [f"{use}.{key}: {value!r}" for key, value in (raw[section][name] or {}).items()
                     if raw["cloud"][key] == value]
    assert not repeated, f"cloud settings repeated from `cloud` (delete them there): {repeated}"


def test_cloud_block_reaches_every_use_that_does_not_set_a_key() -> None:
    params = load_params(PARAMS_FILE, ["cloud.outlier_std_ratio=3.5", "cloud.n_points=2048",
                                       "demos.identify_cloud.outlier_std_ratio=1.5"])
    assert params.track.cloud.outlier_std_ratio == params.demos.policy_cloud.outlier_std_ratio == 3.5
    assert params.demos.identify_cloud.outlier_std_ratio == 1.5
    assert params.track.cloud.n_points == params.demos.identify_cloud.n_points == 2048
    assert params.demos.policy_cloud.n_points == 1024  # set by demos.policy_cloud itself
    assert params.track.cloud.workspace_min[2] < params.demos.identify_cloud.workspace_min[2]


def test_every_stage_reading_a_cloud_depends_on_the_cloud_block() -> None:
    stages = yaml.safe_load((REPO_ROOT / "dvc.yaml").read_text())["stages"]
    missing = []
    for name, stage in stages.items():
        listed = [str(p) for p in stage.get("do", stage).get("params", [])]
        reads_cloud = any(use == p or use.startswith(f"{p}.") for use in CLOUD_USES for p in listed)
        if reads_cloud and "cloud" not in listed:
            missing.append(name)
    assert not missing, f"stages reading a cloud use without `cloud` in their dvc.yaml params: {missing}"
