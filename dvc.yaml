# The DexKnot pipeline. Every knob is in params.yaml; each stage is a thin script
# in stages/ calling the library in src/dexknot/. Run with `make repro` (or
# `dvc repro` inside the activated .venv).
stages:
  synth:
    cmd: python stages/synth.py
    deps:
      - stages/synth.py
      - src/dexknot/sim
      - src/dexknot/io/recording.py
      - src/dexknot/io/demo_episode.py
      - src/dexknot/robot
      - ${synth.catalog}
    params:
      - seed
      - synth
      - robot
      - knot
    outs:
      - ${synth.out_dir}/recordings
      - ${synth.out_dir}/synth_summary.json
      - ${synth.out_dir}/demos
      - ${synth.out_dir}/demos_summary.json
      - ${synth.figures_dir}/synth_contact_sheet.png
      - ${synth.figures_dir}/synth_video.gif
      - ${synth.demos.figure}
    metrics:
      - ${synth.metrics}:
          cache: false
      - ${synth.demos.metrics}:
          cache: false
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
