# The DexKnot pipeline. Every knob is in params.yaml; each stage is a thin script
# in stages/ calling the library in src/dexknot/. Run with `make repro` (or
# `dvc repro` inside the activated .venv).
stages:
  ingest:
    cmd: python stages/ingest.py
    deps:
      - stages/ingest.py
      - src/dexknot/ingest.py
      - src/dexknot/io
      - ${ingest.recordings_dir}
    params:
      - ingest
    outs:
      - ${ingest.out_dir}
      - ${ingest.report}:
          cache: false
    metrics:
      - ${ingest.metrics}:
          cache: false
