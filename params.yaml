# DexKnot pipeline parameters: the single source of truth for every knob.
# Schema, ranges and help texts: src/dexknot/config.py (`dexknot params show --help-fields`).
# Change a value for one experiment with `dvc exp run -S section.key=value`.

seed: 0

tracking:
  experiment: dexknot

synth:
  catalog: configs/bags.yaml
  bags: []
  deformations: [VC, HC, DC, TF, IF]
  videos_per_bag_deformation: 1
  frames_per_video: 20
  fps: 10.0
  width: 640
  height: 480
  annotation_noise_px: 0.0
  max_handle_stretch: 0.1
  max_retries: 3
  workers: 0
  out_dir: data/raw
  figures_dir: reports/figures
  metrics: reports/metrics/synth.json

ingest:
  recordings_dir: data/raw/recordings
  out_dir: data/ingested
  on_error: fail
  workers: 0
  frames_per_chunk: 1
  compression_level: 3
  max_rotation_error: 0.001
  report: reports/ingest.json
  metrics: reports/metrics/ingest.json
