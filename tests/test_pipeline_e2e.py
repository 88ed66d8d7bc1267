"""End to end: `dvc repro` of the whole pipeline at a tiny scale in a fresh copy of the repo.

Every stage issue extends this test so that CI always runs the full chain.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np
import pytest
import yaml
from omegaconf import OmegaConf

from dexknot.config import load_params
from dexknot.evaluation.knot_validation import UNTHREADING_FAMILIES
from tests.pipeline_repo import make_pipeline_repo, run

pytestmark = pytest.mark.slow

# The tiny scale: 2 bags x 2 deformation states x 4 frames, every stage on 2 processes.
# With about 16 valid frames there are about 120 possible pairs, so p_m is raised from
# the paper's 0.001 to keep the pair set non-empty; a small encoder trains for 1 epoch.
# Demonstrations: 80-step expert attempts (the default plan, the clasp), at most 3 per cell, on 2 bags
# x 2 states, kept when stable (expert.keep=stable: at half the schedule no attempt need tie a knot
# that holds the tug): with the root seed 0 every cell's first attempt is stable (measured), so the
# demos store has two training and two validation episodes; tiny policies train 1 epoch.
# The knot check's validation suite: one case per family and state (VC, TF), 40-step negatives.
# Evaluation: every method on the first seen (bag04) and unseen (bag08) bag, HC, 1 trial of 20 steps;
# the learning curve: DexKnot's one snapshot and the expert on one seen-bag HC trial.
TINY = ["synth.bags=[bag01,bag04]", "synth.deformations=[VC,TF]", "synth.frames_per_video=4", "synth.workers=2",
        "ingest.workers=2", "track.workers=2", "pairs.p_m=0.3", "encoder.max_epochs=1", "encoder.model.n_points=256",
        "encoder.model.sa_npoints=[64,16,8,4]", "encoder.model.feature_dim=64", "encoder.report_frames_per_video=2",
        "expert.bags=[bag04,bag06]", "expert.deformations=[HC,VC]",
        "expert.episodes_per_bag_deformation=1", "expert.max_attempts_per_bag_deformation=3",
        "expert.probe_episodes=0", "expert.steps=80", "expert.keep=stable", "demos.workers=2", "demos.val_fraction=0.5",
        "demos.policy_cloud.n_points=128", "demos.policy_cloud.min_points=32", "policy.train.epochs=1",
        "policy.train.batch_size=16", "policy.network.n_layers=1", "policy.network.d_model=64",
        "policy.network.unet_down_dims=[32,64,128]", "policy.network.image_base_width=16",
        "policy.train.max_val_batches=1", "evaluate.bags_per_set=1", "evaluate.deformations=[HC]",
        "evaluate.trials=1", "evaluate.steps=20", "evaluate.workers=2",
        "check_knots.deformations=[VC,TF]", "check_knots.negatives_per_deformation=1",
        "check_knots.random_per_deformation=1", "check_knots.steps=40", "check_knots.positive_deformations=[VC]",
        "check_knots.positives_per_deformation=1", "check_knots.constructed_per_deformation=1",
        "check_knots.constructed_deformations=[VC]",
        "check_knots.sheet_cases=2",
        "check_knots.workers=2", "expert.workers=2", "learning_curve.trials=1", "learning_curve.deformations=[HC]",
        "learning_curve.bags_per_set=1",
        "learning_curve.workers=2"]


@pytest.fixture(scope="module")
def pipeline_repo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = make_pipeline_repo(tmp_path_factory.mktemp("repo"), TINY)
    run(root, "dvc", "repro")
    return root


def _data_outs(root: Path) -> dict[str, str]:
    """Hashes of the data and model outputs in dvc.lock (metrics hold run ids and timings)."""
    lock = yaml.safe_load((root / "dvc.lock").read_text())
    # The deploy bundle's manifest records run provenance (git commit, MLflow run ids) by design.
    return {o["path"]: o["md5"] for stage in lock["stages"].values() for o in stage.get("outs", [])
            if o["path"].startswith(("data/", "models/")) and o["path"] != "models/bundle"}


def test_repro_writes_every_stage_output(pipeline_repo: Path) -> None:
    synth = json.loads((pipeline_repo / "reports" / "metrics" / "synth.json").read_text())
    assert synth["videos"] == 4 and synth["frames"] == 16
    assert (pipeline_repo / "reports" / "figures" / "synth_contact_sheet.png").stat().st_size > 10_000
    expert = json.loads((pipeline_repo / "reports" / "metrics" / "expert.json").read_text())
    assert expert["episodes_kept"] == 4 and expert["keep"] == "stable", expert
    knot_check = json.loads((pipeline_repo / "reports" / "metrics" / "knot_check.json").read_text())
    # 15 cases: 12 negatives, the constructed clasp's control, the expert's episode and one constructed
    # clasp. The threaded families hold a tug midway (the clasp's leaned eye): only the final tug counts.
    overall = knot_check["overall"]
    assert knot_check["false_positives"] == 0, knot_check
    assert knot_check["negatives"] + knot_check["positives"] + overall["unlabelled"] == 15, knot_check
    # Only an undone threading whose bight stayed through the eye may be unlabelled; every case says
    # whether a handle lies through the other's eye at its end.
    cases = json.loads((pipeline_repo / "reports" / "knot_check.json").read_text())["cases"]
    assert all("through_eye" in c for c in cases)
    assert all(c["family"] in UNTHREADING_FAMILIES and c["through_eye"] for c in cases if c["label"] is None)
    assert knot_check["families"]["expert"]["tp"] == 1, knot_check["families"]["expert"]
    # A positive family's word is verified by the label pulls: every vouched case carries all of them.
    pulls = len(load_params(pipeline_repo / "params.yaml").check_knots.label_pulls.force_n)
    vouched = [c for c in cases if c["vouched"]]
    assert vouched and all(len(c["label_pulls"]) == pulls for c in vouched), vouched
    assert all(c["label_pulls"] is None for c in cases if not c["vouched"])
    assert knot_check["vouched_positives"] == len(vouched) and "label_rejected" in knot_check["overall"]
    assert set(knot_check["families"]) == {"still", "random", "threaded_released", "threaded_pulled_back",
                                           "hooks_without_threading", "own_handle_holds", "expert",
                                           "constructed", "constructed_unwrapped"}
    assert (pipeline_repo / "reports" / "figures" / "knot_check.png").stat().st_size > 10_000
    # One EMA snapshot per epoch (1 epoch), one seen-bag HC trial each, and the expert on the same start.
    curve = json.loads((pipeline_repo / "reports" / "metrics" / "learning_curve.json").read_text())
    assert len(curve["curve"]["dexknot"]) == 1 and curve["reference"]["trials"] == curve["trials_per_snapshot"] == 1
    assert (pipeline_repo / "reports" / "figures" / "policy_learning_curve.png").stat().st_size > 10_000
    assert len(list((pipeline_repo / "data" / "raw" / "demos").glob("*.hdf5"))) == expert["episodes_kept"]
    assert (pipeline_repo / "reports" / "figures" / "expert_episode.gif").stat().st_size > 10_000
    index = json.loads((pipeline_repo / "data" / "ingested" / "index.json").read_text())
    assert [(v["bag_id"], v["deformation"], v["n_frames"]) for v in index["videos"]] == [
        ("bag01", "TF", 4), ("bag01", "VC", 4), ("bag04", "TF", 4), ("bag04", "VC", 4)]
    metrics = json.loads((pipeline_repo / "reports" / "metrics" / "ingest.json").read_text())
    assert metrics["videos_ingested"] == 4
    with sqlite3.connect(pipeline_repo / "mlflow.db") as db:
        names = [row[0] for row in db.execute("select name from runs where run_uuid = ?", (metrics["mlflow_run_id"],))]
    assert names == ["ingest"]
    shown = run(pipeline_repo, "dvc", "metrics", "show", "--json").stdout
    assert "videos_ingested" in shown


def test_repro_nests_every_stage_run_under_one_parent_and_views_an_episode(pipeline_repo: Path) -> None:
    run_ids = {json.loads(path.read_text()).get("mlflow_run_id")
               for path in (pipeline_repo / "reports" / "metrics").glob("*.json")} - {None}
    marks = ",".join("?" * len(run_ids))
    with sqlite3.connect(pipeline_repo / "mlflow.db") as db:
        parents = [row[0] for row in db.execute(
            f"select value from tags where key = 'mlflow.parentRunId' and run_uuid in ({marks})", tuple(run_ids))]
    # One `dvc repro`, one parent run in MLflow: every stage's run (each with a metrics file) is under it.
    assert len(run_ids) >= 10 and len(parents) == len(run_ids) and len(set(parents)) == 1, (len(run_ids), parents)
    episode = sorted((pipeline_repo / "data" / "raw" / "demos").glob("*.hdf5"))[0]
    recording = pipeline_repo / "reports" / "view" / "first.rrd"
    run(pipeline_repo, "dexknot", "view", str(episode), "--out", str(recording))
    assert recording.stat().st_size > 1_000


def _changed_stages(root: Path) -> set[str]:
    return set(json.loads(run(root, "dvc", "status", "--json").stdout))


def test_dvc_reruns_exactly_what_a_change_affects(pipeline_repo: Path) -> None:
    assert _changed_stages(pipeline_repo) == set()
    normalizer = pipeline_repo / "src" / "dexknot" / "policy" / "normalizer.py"
    params = pipeline_repo / "params.yaml"
    original_code, original_params = normalizer.read_text(), params.read_text()
    try:
        normalizer.write_text(original_code + "\n# edited\n")
        changed = _changed_stages(pipeline_repo)
        assert {"train_policy@dexknot", "train_policy@dp3", "train_policy@dp"} <= changed, changed
        assert not changed & {"synth", "expert", "ingest", "track", "pairs", "train_encoder", "demos"}, changed
        normalizer.write_text(original_code)
        edited = OmegaConf.load(params)
        edited.expert.script.hook_offset = 0.013
        OmegaConf.save(edited, params)
        changed = _changed_stages(pipeline_repo)
        assert "expert" in changed and "synth" not in changed and "ingest" not in changed, changed
    finally:
        normalizer.write_text(original_code)
        params.write_text(original_params)
    assert _changed_stages(pipeline_repo) == set()


def test_repro_tracks_every_video_and_samples_pairs(pipeline_repo: Path) -> None:
    tracks = json.loads((pipeline_repo / "data" / "tracks" / "index.json").read_text())
    assert [(v["video_id"], v["n_frames"]) for v in tracks["videos"]] == [
        ("bag01_TF_001", 4), ("bag01_VC_001", 4), ("bag04_TF_001", 4), ("bag04_VC_001", 4)]
    assert tracks["n_points"] == 4096
    tracking = json.loads((pipeline_repo / "reports" / "metrics" / "tracking.json").read_text())
    assert tracking["videos"] == 4 and tracking["frames"] == 16 and tracking["frames_valid"] > 0
    assert tracking["frames_per_second"] > 0
    for label in ("overall", "VC", "TF"):
        quality = tracking["quality"][label]
        assert 0 <= quality["average_jaccard"] <= 100 and 0 <= quality["delta_avg"] <= 100
        assert quality["kp3d_mean_mm"] >= 0
    report = json.loads((pipeline_repo / "reports" / "track.json").read_text())
    assert [v["status"] for v in report["videos"]] == ["ok"] * 4
    assert (pipeline_repo / "reports" / "figures" / "tracking_error.png").stat().st_size > 10_000
    pairs = json.loads((pipeline_repo / "reports" / "metrics" / "pairs.json").read_text())
    assert pairs["count"] > 0 and pairs["n_frames"] == tracking["frames_valid"]
    assert set(pairs["pairs_per_bag"]) <= {"bag01", "bag04"} and 0 <= pairs["cross_bag_share"] <= 1
    with np.load(pipeline_repo / "data" / "pairs" / "pairs.npz") as data:
        assert len(data["frame_a"]) == pairs["count"]
    with sqlite3.connect(pipeline_repo / "mlflow.db") as db:
        names = {row[0] for row in db.execute("select name from runs where run_uuid in (?, ?)",
                                              (tracking["mlflow_run_id"], pairs["mlflow_run_id"]))}
    assert names == {"track", "pairs"}


def test_repro_trains_the_encoder_and_reports_identification(pipeline_repo: Path) -> None:
    from dexknot.correspondence.bundle import load_bundle

    metrics = json.loads((pipeline_repo / "reports" / "metrics" / "encoder.json").read_text())
    for group in ("TF", "VC", "all"):
        for method in ("learned", "geometric"):
            assert metrics["held_out"][group][method]["mean_error_cm"] >= 0
    bundle = load_bundle(pipeline_repo / "models" / "encoder")
    assert bundle.encoder.config.feature_dim == 64 and bundle.reference.keypoint_features.shape == (10, 64)
    for name in ("encoder_feature_field.png", "encoder_identification.png"):
        assert (pipeline_repo / "reports" / "figures" / name).stat().st_size > 10_000
    with sqlite3.connect(pipeline_repo / "mlflow.db") as db:
        curves = {row[0] for row in db.execute("select key from metrics where run_uuid = ?", (metrics["mlflow_run_id"],))}
    assert {"train_loss_step", "val_id_error_m", "held_out.all.learned.mean_error_cm"} <= curves


def test_encoder_scaling_trains_one_encoder_per_rate_and_measures_the_robot_scenes(pipeline_repo: Path,
                                                                                   tmp_path: Path) -> None:
    """`dexknot encoder-scaling` on the pipeline's own track store and demonstrations: more pairs at
    the higher rate, the stage's held-out error for each, and the robot's first frames and one
    episode along its length identified as the demos stage does."""
    out = tmp_path / "scaling"
    stage_outputs = [pipeline_repo / "reports" / "metrics" / "encoder.json", pipeline_repo / "data" / "pairs" / "pairs.npz",
                     pipeline_repo / "models" / "encoder" / "encoder.safetensors"]
    before = [path.read_bytes() for path in stage_outputs]
    run(pipeline_repo, "dexknot", "encoder-scaling", "--set", "encoder_scaling.p_m=[0.2,0.6]",
        "--set", f"encoder_scaling.work_dir={out}", "--set", f"encoder_scaling.metrics={out}/metrics.json",
        "--set", f"encoder_scaling.figure={out}/scaling.png", "--set", "encoder_scaling.along_episodes=1")
    result = json.loads((out / "metrics.json").read_text())
    low, high = result["rates"]
    assert (low["p_m"], high["p_m"]) == (0.2, 0.6) and 0 < low["training_pairs"] < high["training_pairs"]
    demos = json.loads((pipeline_repo / "reports" / "metrics" / "demos.json").read_text())
    for row in (low, high):
        assert row["held_out_mean_cm"] > 0 and len(row["history"]) == row["epochs_run"]
        robot = row["robot"]
        assert robot["first_frame_episodes"] == demos["episodes"] and robot["first_frame_mean_m"] > 0
        assert robot["along_episodes"] == 1 and 0 <= robot["along_stale_share"] <= 1 and robot["along_median_m"] > 0
        assert (out / f"p_m_{row['p_m']:g}" / "encoder" / "encoder.safetensors").is_file()
    assert (out / "scaling.png").stat().st_size > 10_000
    assert [path.read_bytes() for path in stage_outputs] == before  # the pipeline's own outputs are untouched


def test_repro_preprocesses_demonstrations_and_trains_every_method(pipeline_repo: Path) -> None:
    demos = json.loads((pipeline_repo / "reports" / "metrics" / "demos.json").read_text())
    assert demos["episodes"] == 4 and demos["val_episodes"] == 2 and demos["steps"] == 320
    assert demos["keypoint_error_mean_m"] > 0
    # Error and validity apart for the true keypoints the camera sees and those the hands hide.
    assert 0 < demos["keypoint_error_visible_share"] <= 1 and 0 <= demos["keypoint_error_valid_when_visible"] <= 1
    assert (pipeline_repo / "reports" / "figures" / "demos_keypoint_error.png").stat().st_size > 1000
    runs = {}
    for method in ("dexknot", "dp3", "dp"):
        metrics = json.loads((pipeline_repo / "reports" / "metrics" / f"train_policy_{method}.json").read_text())
        assert metrics["val_action_mse"] > 0 and metrics["global_step"] > 0
        # Where the hands close, open loop: every kept demonstration knots, so its hands close.
        assert metrics["pinch_train"]["hands"] >= 2 and metrics["pinch_val"]["mean_m"] > 0
        assert (pipeline_repo / "models" / "policy" / method / "model.safetensors").is_file()
        runs[metrics["mlflow_run_id"]] = method
        config = json.loads((pipeline_repo / "models" / "policy" / method / "config.json").read_text())["policy"]
        # DexKnot reads each keypoint's validity flag (policy.obs.keypoint_validity); DP crops its images.
        assert config["keypoint_validity"] is (method == "dexknot")
        assert config["image_crop_fraction"] == 0.9
    with sqlite3.connect(pipeline_repo / "mlflow.db") as db:
        names = {row[0] for row in db.execute("select name from runs where run_uuid in (?, ?, ?)", tuple(runs))}
    assert names == {"train_policy@dexknot", "train_policy@dp3", "train_policy@dp"}


def test_data_scaling_trains_one_policy_per_level_on_nested_demonstrations(pipeline_repo: Path,
                                                                            tmp_path: Path) -> None:
    """`dexknot data-scaling` on the pipeline's own world: one expert run serves both levels, the level
    with the expert stage's budget is the pipeline's demonstration set byte for byte, each level's
    policy runs the learning curve's trial, and the pipeline's own outputs are untouched."""
    out = tmp_path / "data_scaling"
    stage_outputs = [pipeline_repo / "models" / "policy" / "dexknot" / "model.safetensors",
                     pipeline_repo / "reports" / "metrics" / "train_policy_dexknot.json",
                     pipeline_repo / "data" / "raw" / "demos_summary.json"]
    before = [path.read_bytes() for path in stage_outputs]
    done = run(pipeline_repo, "dexknot", "data-scaling", "--set", "data_scaling.episodes_per_cell=[1,2]",
        "--set", "data_scaling.attempts_per_episode=3", "--set", "data_scaling.workers=2",
        "--set", f"data_scaling.work_dir={out}", "--set", f"data_scaling.metrics={out}/metrics.json",
        "--set", f"data_scaling.table={out}/table.md", "--set", f"data_scaling.figure={out}/scaling.png")
    # The progress lines of each level reach the user (the CLI's root logger starts at WARNING).
    assert "data scaling: 4 demonstrations (1 per cell)" in done.stderr
    result = json.loads((out / "metrics.json").read_text())
    small, large = result["levels"]
    own = json.loads((pipeline_repo / "data" / "raw" / "demos_summary.json").read_text())["episodes"]
    assert small["demonstrations"] == len(own) == 4 < large["demonstrations"]
    for name in own:
        assert (out / "dexknot_4" / "episodes" / name).read_bytes() == \
            (pipeline_repo / "data" / "raw" / "demos" / name).read_bytes()
    for row in (small, large):
        assert row["trials"] == result["trials_per_level"] == 1 and row["steps"] > 0 and row["epochs"] == 1
        assert row["val_pinch_error_m"] is None or row["val_pinch_error_m"] > 0
        assert (out / f"dexknot_{row['demonstrations']}" / "policy" / "dexknot" / "model.safetensors").is_file()
    assert result["reference"]["trials"] == 1
    table = (out / "table.md").read_text()
    assert "| 4 | 1 | 1 |" in table and "| expert (ceiling) |" in table
    assert (out / "scaling.png").stat().st_size > 10_000
    assert [path.read_bytes() for path in stage_outputs] == before


def test_repro_evaluates_every_method_closed_loop(pipeline_repo: Path) -> None:
    metrics = json.loads((pipeline_repo / "reports" / "metrics" / "eval.json").read_text())
    assert metrics["trials"] == 10  # three policies and the expert and random reference rows, 2 bags
    for method in ("dexknot", "dp3", "dp", "oracle", "random"):
        for split in ("seen", "unseen"):
            cell = metrics["methods"][method][split]["HC"]
            assert cell["trials"] == 1 and cell["ci95_low"] <= cell["success_rate"] <= cell["ci95_high"]
    assert metrics["methods"]["dexknot"]["seen"]["all"]["keypoint_error_m"] > 0
    assert 0 < metrics["methods"]["dexknot"]["seen"]["all"]["keypoint_seen_share"] <= 1
    trials = json.loads((pipeline_repo / "reports" / "eval.json").read_text())["trials"]
    assert {(t["bag_id"], t["split"]) for t in trials} == {("bag04", "seen"), ("bag08", "unseen")}
    for split in ("seen", "unseen"):
        table = (pipeline_repo / "reports" / "tables" / f"{split}.md").read_text()
        assert "| DexKnot |" in table and "| DP3 |" in table and "| DP |" in table and "| Random |" in table
    for name in ("eval_success.png", "eval_stage_reach.png", "eval_rollouts.gif"):
        assert (pipeline_repo / "reports" / "figures" / name).stat().st_size > 1000
    assert "reports/metrics/eval.json" in run(pipeline_repo, "dvc", "metrics", "show", "--json").stdout
    plots = run(pipeline_repo, "dvc", "plots", "show", "--json").stdout
    assert "eval_success.json" in plots and "eval_stage_reach.png" in plots


def test_repro_deploys_a_verified_bundle_registered_as_production(pipeline_repo: Path) -> None:
    import mlflow

    from dexknot.deploy.bundle import verify_bundle
    from dexknot.deploy.releases import ReleaseStore

    metrics = json.loads((pipeline_repo / "reports" / "metrics" / "deploy.json").read_text())
    version = verify_bundle(pipeline_repo / "models" / "bundle")["bundle_version"]
    assert ReleaseStore(pipeline_repo / "models" / "deployed").current.name == version
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{pipeline_repo / 'mlflow.db'}")
    production = client.get_model_version_by_alias("dexknot-policy", "production")
    assert production.tags["dexknot.bundle_version"] == version
    assert int(production.version) == metrics["registered_model_version"]


def test_forced_rerun_reproduces_identical_outputs(pipeline_repo: Path) -> None:
    before = _data_outs(pipeline_repo)
    assert {"data/tracks", "data/pairs"} <= set(before)
    run(pipeline_repo, "dvc", "repro", "--force")
    assert _data_outs(pipeline_repo) == before


def test_queued_ablation_logs_into_main_store(pipeline_repo: Path) -> None:
    run(pipeline_repo, "git", "add", "-A")
    run(pipeline_repo, "git", "commit", "-qm", "baseline results")
    # The README's "w/o TAP" ablation, queued as documented: DexKnot only, up to the evaluation.
    run(pipeline_repo, "dvc", "exp", "run", "--queue", "-n", "wo-tap", "-S", "demos.keypoint_source=reidentify",
        "-S", "evaluate.keypoint_source=reidentify", "-S", "trained_methods=[dexknot]",
        "-S", "evaluate.methods=[dexknot]", "evaluate")
    # `--run-all` runs the queue in the foreground (`dvc queue start` would start a background worker).
    run(pipeline_repo, "dvc", "exp", "run", "--run-all")
    assert "Success" in run(pipeline_repo, "dvc", "queue", "status").stdout
    shown = json.loads(run(pipeline_repo, "dvc", "exp", "show", "--json").stdout)
    assert "wo-tap" in json.dumps(shown)
    with sqlite3.connect(pipeline_repo / "mlflow.db") as db:
        rows = list(db.execute(
            "select r.name, s.value from runs r join tags t on t.run_uuid = r.run_uuid "
            "join tags s on s.run_uuid = r.run_uuid and s.key = 'dexknot.stage' "
            "where t.key = 'dvc.exp_name' and t.value = 'wo-tap'"))
    # Every stage the changed params reran logged one run, named after the experiment; upstream stages did not rerun.
    stages = [stage for _, stage in rows]
    assert {"demos", "evaluate"} <= set(stages) and "train_encoder" not in stages and "deploy" not in stages
    assert [stage for stage in stages if stage.startswith("train_policy")] == ["train_policy@dexknot"]
    assert len(stages) == len(set(stages))
    # Each stage run is named after its stage, nested under the experiment's parent run "wo-tap".
    assert all(name == stage for name, stage in rows), rows
    with sqlite3.connect(pipeline_repo / "mlflow.db") as db:
        parents = {row[0] for row in db.execute(
            "select p.name from runs p join tags t on t.value = p.run_uuid and t.key = 'mlflow.parentRunId' "
            "join tags e on e.run_uuid = t.run_uuid and e.key = 'dvc.exp_name' and e.value = 'wo-tap'")}
    assert parents == {"wo-tap"}, parents
    # The experiment reran the evaluation: the ablation table lists it next to the baseline.
    run(pipeline_repo, "python", "-m", "dexknot.cli", "report", "ablation")
    ablation = (pipeline_repo / "reports" / "tables" / "ablation.md").read_text()
    assert "| wo-tap |" in ablation and "| HC |" in ablation.splitlines()[4]
