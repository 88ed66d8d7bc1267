"""The `dexknot` command: params, ingest, doctor (and more as stages arrive)."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path

from dexknot.pipeline import configure_logging

log = logging.getLogger("dexknot")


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


def _ingest(args: argparse.Namespace) -> int:
    from dexknot.config import load_params
    from dexknot.ingest import ingest_recordings

    cfg = load_params(args.params).ingest
    report = ingest_recordings([Path(p) for p in args.recordings], args.out or cfg.out_dir, on_error=cfg.on_error,
                               workers=cfg.workers, frames_per_chunk=cfg.frames_per_chunk,
                               compression_level=cfg.compression_level,
                               max_rotation_error=cfg.max_rotation_error, merge_index=True)
    for entry in report.ingested:
        print(f"ingested {entry['video_id']}: {entry['n_frames']} frames, {entry['bag_id']} {entry['deformation']}")
    return 0


def _doctor(args: argparse.Namespace) -> int:
    from dexknot.doctor import run_doctor

    results = run_doctor()
    for check in results:
        print(f"[{'ok' if check.ok else 'FAIL'}] {check.name}: {check.detail}")
    return 0 if all(c.ok for c in results) else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dexknot", description=__doc__)
    parser.add_argument("--params", default="params.yaml", help="params file (default: params.yaml)")
    commands = parser.add_subparsers(dest="command", required=True)

    params = commands.add_parser("params", help="inspect params.yaml")
    params_cmds = params.add_subparsers(dest="params_command", required=True)
    show = params_cmds.add_parser("show", help="print the resolved, validated params")
    show.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                      help="override like `dvc exp run -S` (repeatable)")
    show.add_argument("--help-fields", action="store_true", help="list every key with its help and range")
    show.set_defaults(func=_params_show)

    ingest = commands.add_parser("ingest", help="validate recordings and add them to the ingested store")
    ingest.add_argument("recordings", nargs="+", help="recording folders or RealSense .bag/.db3 files")
    ingest.add_argument("--out", help="store folder (default: ingest.out_dir)")
    ingest.set_defaults(func=_ingest)

    doctor = commands.add_parser("doctor", help="check this machine: packages, EGL, open3d, MLflow, disk")
    doctor.set_defaults(func=_doctor)
    return parser


def main(argv: list[str] | None = None) -> int:
    from dexknot.config import ParamsError
    from dexknot.ingest import IngestError
    from dexknot.io.recording import RecordingError

    configure_logging(logging.WARNING)
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ParamsError, IngestError, RecordingError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
