"""The `dexknot` command: params, preset (named params overrides), ingest, annotate, view (an episode in
Rerun), report, doctor, serve (the robot runtime), robot-client (the simulated robot through the runtime),
push and rollback of bundles."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path

from dexknot.core.logs import configure_logging

log = logging.getLogger("dexknot")
DEFAULT_PARAMS = "params.yaml"


def _log_info() -> None:
    """Log at INFO from here on: main() configured the root logger at WARNING, and a second
    ``logging.basicConfig`` does not reconfigure it (the encoder-scaling lines were lost so)."""
    logging.getLogger().setLevel(logging.INFO)


def _field_help(obj, prefix: str = ""):
    """(dotted key, field metadata) for every leaf of a params dataclass."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            yield from _field_help(value, f"{prefix}{f.name}.")
        else:
            yield f"{prefix}{f.name}", f.metadata


def _params_show(args: argparse.Namespace) -> int:
    from dexknot.config import load_params, to_yaml

    params = load_params(args.params, args.set)
    if args.help_fields:
        for key, meta in _field_help(params):
            allowed = "".join(f" {name}={meta[name]}" for name in ("choices", "min", "max") if meta.get(name) is not None)
            print(f"{key}: {meta.get('help', '')}{allowed}")
    else:
        print(to_yaml(params), end="")
    return 0


def _preset(args: argparse.Namespace) -> int:
    from dexknot.presets import apply_presets, preset_names, preset_summary, presets_dir

    folder = presets_dir(args.params)
    if not args.names:
        for name in preset_names(folder):
            print(f"{name}: {preset_summary(folder, name)}")
        return 0
    changes = apply_presets(args.params, args.names, dry_run=args.dry_run)
    for change in changes:
        print(f"{change.key}: {change.old!r} -> {change.new!r}")
    verb = "would change" if args.dry_run else "changed"
    print(f"{verb} {len(changes)} values in {args.params} (presets {', '.join(args.names)})")
    return 0


def _ingest_params(path: str):
    """``ingest`` of the params file; its defaults outside a repository (no ./params.yaml, none named)."""
    from dexknot.config import load_params
    from dexknot.config.ingest import IngestParams

    if path == DEFAULT_PARAMS and not Path(path).is_file():
        log.info("no %s here: ingest uses its default settings", DEFAULT_PARAMS)
        return IngestParams()
    return load_params(path).ingest


def _ingest_inputs(paths: list[str]) -> list[Path]:
    """Recordings named on the command line, absolute; a folder of recordings gives its recordings."""
    from dexknot.io.ingest import discover_recordings

    out: list[Path] = []
    for name in paths:
        path = Path(name).resolve()  # source_path in the store must not depend on where ingest ran
        if path.is_dir() and not (path / "meta.json").is_file():
            out.extend(discover_recordings(path))
        else:
            out.append(path)
    return out


def _ingest(args: argparse.Namespace) -> int:
    from dexknot.io.ingest import ingest_recordings

    cfg = _ingest_params(args.params)
    report = ingest_recordings(_ingest_inputs(args.recordings), args.out or cfg.out_dir, on_error=cfg.on_error,
                               workers=cfg.workers, frames_per_chunk=cfg.frames_per_chunk,
                               compression_level=cfg.compression_level,
                               max_rotation_error=cfg.max_rotation_error, merge_index=True)
    for entry in report.ingested:
        print(f"ingested {entry['video_id']}: {entry['n_frames']} frames, {entry['bag_id']} {entry['deformation']}")
    return 0


def _view(args: argparse.Namespace) -> int:
    from dexknot.annotate.episode_view import view_episode
    from dexknot.config import load_params
    from dexknot.config.perception import CloudParams

    if args.params == DEFAULT_PARAMS and not Path(args.params).is_file():
        log.info("no %s here: the bag cloud uses the default cloud settings", DEFAULT_PARAMS)
        cloud = CloudParams()
    else:
        cloud = load_params(args.params).cloud
    written = view_episode(args.episode, cloud, out=args.out, connect=args.connect)
    print(f"wrote {written}; open it with: rerun {written}" if written else f"streamed {args.episode} to Rerun")
    return 0


def _annotate(args: argparse.Namespace) -> int:
    from dexknot.annotate.importers import AnnotationImportError
    from dexknot.annotate.proposals import ProposalError

    try:
        return _annotate_recordings(args)
    except (AnnotationImportError, ProposalError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1


def _annotate_recordings(args: argparse.Namespace) -> int:
    from dexknot.annotate.importers import import_coco, import_labelme
    from dexknot.annotate.proposals import ProposalError, load_proposer, measure_proposals
    from dexknot.annotate.recordings import RecordingSet
    from dexknot.annotate.server import AnnotationServer, AnnotationSession
    from dexknot.config import load_params
    from dexknot.core.seeds import stage_seed
    from dexknot.io.atomic import atomic_write_json

    params = load_params(args.params)
    cfg = params.annotate
    recordings = RecordingSet(args.recordings_dir, params.ingest.max_rotation_error)
    names = args.names.split(",") if args.names else None
    if args.import_coco or args.import_labelme:
        imported = (import_coco(args.import_coco, recordings.ids, names) if args.import_coco
                    else import_labelme(args.import_labelme, recordings.ids, names))
        for video_id, keypoints in imported.items():
            saved = recordings.save(video_id, {"keypoints": keypoints.tolist()}, None, cfg.move_threshold_px)
            print(f"imported {video_id}: {saved.annotations_path}")
        return 0
    encoder_dir = args.encoder or cfg.encoder
    proposer = load_proposer(encoder_dir, params.track, params.encoder.similarity_threshold,
                             stage_seed(params.seed, "annotate"), cfg.device) if encoder_dir else None
    if args.measure:
        if proposer is None:
            raise ProposalError("--measure needs an encoder: --encoder models/encoder (or annotate.encoder)")
        result = measure_proposals(proposer, (recordings.get(v) for v in recordings.ids), cfg.move_threshold_px)
        atomic_write_json(args.out or cfg.metrics, result)
        for prompt in ("whole_image_prompt", "box_prompt"):
            if result[prompt] is None:
                continue
            summary = result[prompt]["encoder_proposals"]["all"]
            print(f"{prompt}: proposals on {summary['n_recordings']} recordings: mean {summary['mean_px']} px, "
                  f"{summary['share_beyond_threshold']:.0%} beyond {cfg.move_threshold_px} px")
        print(f"wrote {args.out or cfg.metrics}")
        return 0
    server = AnnotationServer(AnnotationSession(recordings, proposer, params.track.keypoints, cfg.move_threshold_px),
                              args.port)
    print(f"annotating {len(recordings.ids)} recordings in {recordings.root}: open {server.url} (Ctrl+C stops)",
          flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    effort = recordings.effort()
    print(f"{sum(recordings.is_annotated(v) for v in recordings.ids)} of {len(recordings.ids)} recordings annotated; "
          f"proposals used on {effort['n_recordings_proposed']}: {effort['n_accepted']} points accepted, "
          f"{effort['n_moved']} moved (mean {effort['mean_moved_px']} px)")
    return 0


def _doctor(args: argparse.Namespace) -> int:
    from dexknot.doctor import run_doctor

    results = run_doctor()
    for check in results:
        print(f"[{'ok' if check.ok else 'FAIL'}] {check.name}: {check.detail}")
    return 0 if all(c.ok for c in results) else 1


def _report_ablation(args: argparse.Namespace) -> int:
    from dexknot.config import load_params
    from dexknot.evaluation.ablation import AblationError, collect_ablation

    cfg = load_params(args.params).evaluate
    out = args.out or str(Path(cfg.tables_dir) / "ablation.md")
    try:
        path = collect_ablation(out, args.method, cfg.deformations, rev=args.rev)
    except AblationError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {path}")
    return 0


def _check_knots(args: argparse.Namespace) -> int:
    import dataclasses

    from dexknot.config import load_params
    from dexknot.core.seeds import stage_seed
    from dexknot.evaluation.knot_validation import confusion, contact_sheet, run_suite
    from dexknot.io.atomic import atomic_write_json

    params = load_params(args.params)
    cfg = params.check_knots
    if args.families:
        cfg = dataclasses.replace(cfg, families=args.families.split(","))
    results = run_suite(cfg, params.synth, params.expert, params.robot, params.knot, stage_seed(params.seed, "check_knots"))
    atomic_write_json(cfg.report, {"cases": [{k: v for k, v in r.items() if k != "frames"} for r in results]})
    summary = confusion(results)
    atomic_write_json(cfg.metrics, summary)
    sheet = contact_sheet(results, cfg.figure)
    for family, row in summary["families"].items():
        print(f"{family:>24}: {row['cases']:4d} cases  tp {row['tp']:3d}  fp {row['fp']:3d}  tn {row['tn']:3d}  "
              f"fn {row['fn']:3d}  unstable {row['unstable']:3d}")
    print(f"false positives {summary['false_positives']} of {summary['negatives']} negatives; "
          f"true positives {summary['overall']['tp']} of {summary['positives']}; wrote {cfg.metrics}, {sheet}")
    return 1 if summary["false_positives"] else 0


def _encoder_scaling(args: argparse.Namespace) -> int:
    from dexknot.config import load_params
    from dexknot.training.encoder_scaling import run_encoder_scaling

    _log_info()  # each rate's line: pairs, seconds, errors
    params = load_params(args.params, args.set)
    result = run_encoder_scaling(params)
    for row in result["rates"]:
        robot = row["robot"]
        first = "-" if robot["first_frame_mean_m"] is None else f"{100 * robot['first_frame_mean_m']:.2f}"
        along = "-" if robot.get("along_median_m") is None else f"{100 * robot['along_median_m']:.2f}"
        print(f"p_m {row['p_m']:<8g} {row['training_pairs']:6d} training pairs  {row['train_seconds']:7.1f} s  "
              f"held-out {row['held_out_mean_cm']:5.2f} cm  robot first frames {first} cm  along (median) {along} cm")
    print(f"wrote {params.encoder_scaling.metrics}, {params.encoder_scaling.figure}")
    return 0


def _data_scaling(args: argparse.Namespace) -> int:
    from dexknot.config import load_params
    from dexknot.evaluation.data_scaling import run_data_scaling

    _log_info()  # each level's lines: demonstrations, training, success
    params = load_params(args.params, args.set)
    result = run_data_scaling(params)
    reference = result["reference"]
    for row in result["levels"]:
        print(f"{row['demonstrations']:4d} demonstrations  {row['epochs']:3d} epochs  {row['steps']:6d} steps  "
              f"{row['train_seconds']:7.1f} s  success {row['successes']}/{row['trials']}  "
              f"(expert {reference['successes']}/{reference['trials']})")
    cfg = params.data_scaling
    print(f"wrote {cfg.metrics}, {cfg.table}, {cfg.figure}")
    return 0


def _server_params(path: str):
    """``deploy.server`` of the params file, or its defaults where there is none (on the robot)."""
    from dexknot.config import load_params
    from dexknot.config.deploy import DeployParams

    return load_params(path).deploy if Path(path).is_file() else DeployParams()


def _serve(args: argparse.Namespace) -> int:
    from dexknot.deploy.targets import read_token
    from dexknot.runtime.server import RuntimeStartError, ServerConfig, run_server

    _log_info()  # deploys, rollbacks and refused tokens
    deploy = _server_params(args.params)
    server = deploy.server
    token = read_token(server.token_env, server.token_file_env)
    if token is None:
        log.warning("no deploy token in $%s or $%s: the deploy endpoint refuses every upload",
                    server.token_env, server.token_file_env)
    config = ServerConfig(host=args.host or server.host, port=args.port or server.port,
                          deploy_port=args.deploy_port or server.deploy_port,
                          inference_threads=args.inference_threads or server.inference_threads,
                          torch_threads=args.torch_threads or server.torch_threads,
                          max_sessions=server.max_sessions, max_pending_starts=server.max_pending_starts,
                          max_message_bytes=server.max_message_bytes, max_upload_bytes=server.max_upload_bytes,
                          keep_releases=deploy.keep_releases,
                          token=token)
    bundle = args.bundle
    if args.registry:
        import tempfile

        from dexknot.deploy.deploy_stage import download_registered

        bundle = download_registered(args.registry, tempfile.mkdtemp(prefix="dexknot-registry."))
    try:
        run_server(bundle, config)
    except RuntimeStartError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0


def _robot_client(args: argparse.Namespace) -> int:
    import json

    from openpi_client.websocket_client_policy import WebsocketClientPolicy
    from websockets.exceptions import ConnectionClosed

    from dexknot.config import load_params
    from dexknot.evaluation.closed_loop import EvaluationError
    from dexknot.io.atomic import atomic_write_json
    from dexknot.runtime.robot_client import RobotClientError, compare_in_process, run_sim_episode

    _log_info()
    flags = {"host": args.host, "steps": args.steps, "bag_id": args.bag, "deformation": args.deformation,
             "trial": args.trial, "result": args.out}
    params = load_params(args.params, [f"robot_client.{k}={v}" for k, v in flags.items() if v is not None])
    client = params.robot_client
    port = args.port or params.deploy.server.port
    rate_hz = 0.0 if args.fast else (args.rate or params.robot.control_rate)
    try:
        policy = WebsocketClientPolicy(host=client.host, port=port)
    except OSError as exc:
        print(f"error: no runtime at ws://{client.host}:{port} ({exc}); start `dexknot serve --bundle DIR`",
              file=sys.stderr)
        return 1
    try:
        result, episode = run_sim_episode(params, client, policy, rate_hz)
        if args.compare:
            metadata = policy.get_server_metadata()
            result["compare"] = compare_in_process(params, client, metadata["safety"], episode, metadata["method"])
    except (RobotClientError, EvaluationError, RuntimeError, ConnectionClosed) as exc:
        # RuntimeError: openpi-client's form of the runtime's error text frame
        print(f"error: {exc}", file=sys.stderr)
        return 1
    atomic_write_json(client.result, result)
    print(json.dumps(result, indent=2, sort_keys=True))
    return 0


def _push(args: argparse.Namespace) -> int:
    from dexknot.deploy.targets import parse_target, push

    deploy = _server_params(args.params)
    target = parse_target(args.target, deploy.keep_releases, deploy.server.token_env, deploy.server.token_file_env)
    result = push(target, args.bundle, deploy.timeout_s)
    print(f"pushed {result.version} to {result.target}; active: {result.active_version}")
    return 0


def _rollback(args: argparse.Namespace) -> int:
    from dexknot.deploy.releases import ReleaseStore
    from dexknot.deploy.targets import HttpTarget, LocalTarget, parse_target

    deploy = _server_params(args.params)
    target = parse_target(args.target, deploy.keep_releases, deploy.server.token_env, deploy.server.token_file_env)
    if isinstance(target, HttpTarget):
        print(f"active: {target.rollback(deploy.timeout_s)['active_version']}")
    elif isinstance(target, LocalTarget):
        print(f"active: {ReleaseStore(target.root).rollback().name}")
    else:
        print("error: roll an ssh target back on the host: ln -sfn \"$(readlink previous)\" .c && mv -T .c current",
              file=sys.stderr)
        return 1
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dexknot", description=__doc__)
    parser.add_argument("--params", default=DEFAULT_PARAMS, help=f"params file (default: {DEFAULT_PARAMS})")
    commands = parser.add_subparsers(dest="command", required=True)

    params = commands.add_parser("params", help="inspect params.yaml")
    params_cmds = params.add_subparsers(dest="params_command", required=True)
    show = params_cmds.add_parser("show", help="print the resolved, validated params")
    show.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                      help="override like `dvc exp run -S` (repeatable)")
    show.add_argument("--help-fields", action="store_true", help="list every key with its help and range")
    show.set_defaults(func=_params_show)

    preset = commands.add_parser("preset", help="apply named presets (configs/presets/NAME.yaml) to the params file")
    preset.add_argument("names", nargs="*", metavar="NAME",
                        help="presets applied in order, e.g. `paper gpu`; none = list them")
    preset.add_argument("--dry-run", action="store_true", help="print what would change, write nothing")
    preset.set_defaults(func=_preset)

    ingest = commands.add_parser("ingest", help="validate recordings and add them to the ingested store")
    ingest.add_argument("recordings", nargs="+", help="recording folders or RealSense .bag/.db3 files")
    ingest.add_argument("--out", help="store folder (default: ingest.out_dir)")
    ingest.set_defaults(func=_ingest)

    annotate = commands.add_parser("annotate", help="annotate first-frame keypoints in a local web page "
                                                    "(or import them, or measure encoder proposals)")
    annotate.add_argument("recordings_dir", help="folder of recordings (folders or RealSense .bag/.db3 files)")
    annotate.add_argument("--encoder", help="encoder folder for proposals (default: annotate.encoder)")
    annotate.add_argument("--port", type=int, default=0, help="port on 127.0.0.1 (default: a free one)")
    annotate.add_argument("--measure", action="store_true",
                          help="no page: measure proposals against the ground truth of synthetic recordings")
    annotate.add_argument("--out", help="metrics file of --measure (default: annotate.metrics)")
    source = annotate.add_mutually_exclusive_group()
    source.add_argument("--import-coco", metavar="FILE", help="no page: import a COCO keypoints JSON")
    source.add_argument("--import-labelme", metavar="FILE", nargs="+", help="no page: import LabelMe JSON files")
    annotate.add_argument("--names", help="the export's 10 keypoint names, comma-separated, in our order "
                                          "(default: the export uses our names)")
    annotate.set_defaults(func=_annotate)

    view = commands.add_parser("view", help="log an episode (demonstration HDF5) to Rerun: images, bag cloud, "
                                            "keypoints, joints; an .rrd file when no viewer runs")
    view.add_argument("episode", help="a demonstration episode file (.h5/.hdf5)")
    view.add_argument("--out", help="write this .rrd file (default: stream to a running viewer, "
                                    "else reports/view/<episode>.rrd)")
    view.add_argument("--connect", help="stream to the Rerun viewer at this gRPC URL (rerun+http://HOST:9876/proxy)")
    view.set_defaults(func=_view)

    report = commands.add_parser("report", help="reports collected across DVC experiments")
    report_cmds = report.add_subparsers(dest="report_command", required=True)
    ablation = report_cmds.add_parser("ablation", help="the ablation table from `dvc exp show --json` "
                                                       "(default: evaluate.tables_dir/ablation.md)")
    ablation.add_argument("--method", default="dexknot", help="method whose successes are tabled (default: dexknot)")
    ablation.add_argument("--out", help="Markdown file to write")
    ablation.add_argument("--rev", help="baseline commit whose experiments are tabled (default: HEAD)")
    ablation.set_defaults(func=_report_ablation)

    check = commands.add_parser("check-knots", help="the knot check's labelled validation suite (check_knots "
                                                    "params; the same as the check_knots stage, without MLflow)")
    check.add_argument("--families", help="comma-separated case families (default: check_knots.families)")
    check.set_defaults(func=_check_knots)

    scaling = commands.add_parser("encoder-scaling", help="the correspondence encoder's data-scaling curve "
                                                          "(encoder_scaling params; reads the track store)")
    scaling.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                         help="override a param for this run (repeatable), e.g. --set 'encoder_scaling.p_m=[0.001]'")
    scaling.set_defaults(func=_encoder_scaling)

    data_scaling = commands.add_parser("data-scaling", help="a policy's success against the number of expert "
                                                            "demonstrations (data_scaling params; hours at default "
                                                            "scale)")
    data_scaling.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                              help="override a param for this run (repeatable), e.g. "
                                   "--set 'data_scaling.episodes_per_cell=[9,25]'")
    data_scaling.set_defaults(func=_data_scaling)

    doctor = commands.add_parser("doctor", help="check this machine: packages, EGL, open3d, MLflow, disk")
    doctor.set_defaults(func=_doctor)

    serve = commands.add_parser("serve", help="the robot runtime: serve a bundle over the openpi websocket protocol")
    source = serve.add_mutually_exclusive_group(required=True)
    source.add_argument("--bundle", help="a bundle folder, or a target folder (releases/, current) which also accepts "
                                         "deploys")
    source.add_argument("--registry", help="a registered bundle, e.g. models:/dexknot-policy@production "
                                           "(MLFLOW_TRACKING_URI says which store)")
    serve.add_argument("--host", help="bind address (default deploy.server.host = 127.0.0.1)")
    serve.add_argument("--port", type=int, help="websocket port (default deploy.server.port)")
    serve.add_argument("--deploy-port", type=int, help="HTTP deploy endpoint port (default deploy.server.deploy_port)")
    serve.add_argument("--inference-threads", type=int, help="observations processed in parallel")
    serve.add_argument("--torch-threads", type=int, help="intra-op threads per inference")
    serve.set_defaults(func=_serve)

    client = commands.add_parser("robot-client", help="drive the simulated robot through a running `dexknot serve` "
                                                      "(one evaluation trial over the openpi protocol)")
    client.add_argument("--sim", action="store_true", required=True,
                        help="the simulated robot (the only one built in; a real robot's driver replaces it)")
    client.add_argument("--host", help="runtime address (default robot_client.host)")
    client.add_argument("--port", type=int, help="runtime websocket port (default deploy.server.port)")
    client.add_argument("--steps", type=int, help="control steps (default robot_client.steps)")
    client.add_argument("--rate", type=float, help="control rate in Hz (default robot.control_rate)")
    client.add_argument("--fast", action="store_true", help="run as fast as the runtime answers (tests)")
    client.add_argument("--bag", help="catalog bag (default robot_client.bag_id)")
    client.add_argument("--deformation", help="start-state deformation (default robot_client.deformation)")
    client.add_argument("--trial", type=int, help="evaluation trial index (default robot_client.trial)")
    client.add_argument("--out", help="result JSON (default robot_client.result)")
    client.add_argument("--compare", action="store_true",
                        help="also run the trial in process (evaluate.policy_dir, the runtime's safety settings) "
                             "and report whether actions, joint trajectory and knot result are the same")
    client.set_defaults(func=_robot_client)

    push_cmd = commands.add_parser("push", help="push a bundle to a target (local folder, ssh://, http(s)://)")
    push_cmd.add_argument("bundle", help="the bundle folder (deploy.bundle_dir)")
    push_cmd.add_argument("--target", required=True, help="as deploy.target")
    push_cmd.set_defaults(func=_push)

    rollback = commands.add_parser("rollback", help="make the previous bundle of a target current again")
    rollback.add_argument("--target", required=True, help="a local target folder or a runtime's http(s)://host:port")
    rollback.set_defaults(func=_rollback)
    _params_after_subcommand(commands)
    return parser


def _params_after_subcommand(commands: argparse._SubParsersAction) -> None:
    """Accept ``--params`` after the subcommand too (``dexknot ingest X --params P``), shown in its help."""
    pending = list(commands.choices.values())
    while pending:
        sub = pending.pop()
        # SUPPRESS: when absent here, the value given before the subcommand (or its default) stays.
        sub.add_argument("--params", default=argparse.SUPPRESS, help=f"params file (default: {DEFAULT_PARAMS})")
        for action in sub._actions:
            if isinstance(action, argparse._SubParsersAction):
                pending.extend(action.choices.values())


def main(argv: list[str] | None = None) -> int:
    from dexknot.annotate.episode_view import EpisodeViewError
    from dexknot.config import ParamsError
    from dexknot.deploy.bundle import BundleError
    from dexknot.deploy.targets import TargetError
    from dexknot.io.ingest import IngestError
    from dexknot.io.recording import RecordingError

    configure_logging(logging.WARNING)
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ParamsError, IngestError, RecordingError, BundleError, TargetError, EpisodeViewError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("error: interrupted (Ctrl-C)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
