# stages.deeplab.yaml: the default drive labelled with a DeepLabv3+ of our own in stage 1 instead
# of the oracle (the simulator's truth with noise). `python -m model.segmenter all --config
# stages.deeplab.yaml` first trains it on simulated drives of seeds no label dataset uses and
# exports data/models/deeplab_sim.ts; then `python -m pipeline run --config stages.deeplab.yaml`.
# Everything not set here comes from `base` (deep-merged, this file wins).
base: stages.yaml

dataset:
  name: sim-default-deeplab          # shards go to <paths.shards>/sim-default-deeplab/

paths:
  work: data/work-deeplab            # its own stage outputs: the oracle's in data/work stay valid

stages:
  segment:
    backend: torchscript
    checkpoint: data/models/deeplab_sim.ts   # written by `python -m model.segmenter export`
    input_size: [240, 320]           # [H, W]: must be segmenter.input_size (checked on load)
    device: cpu                      # cuda (+ half: true) on a GPU

segmenter:                           # python -m model.segmenter train | export | evaluate | all
  drives_root: data/raw/segmenter    # drive <s> is <drives_root>/seed-<s:03d>, simulated where missing
  train_seeds: [901, 902, 903, 904]  # reserved: no label dataset uses seeds >= 900 (0 default, 1..16 town)
  heldout_seeds: [951, 952]          # scored, never trained on
  seconds: 12                        # per drive (~34 s of one core each at full camera size)
  preset: default                    # full-size cameras (1280 x 960 stereo, 1024 x 1024 mono)
  frame_stride: 4                    # every 4th image of each of the four cameras: ~590 train images
  heldout_frame_stride: 12           # ~100 held-out images, scored at full size through the torchscript backend
  input_size: [240, 320]             # what the network sees (a quarter of the stereo image's side)
  width: 0.5                         # MobileNetV2 x0.5 backbone, 128-channel ASPP / decoder: 0.71 M parameters
  steps: 450                         # batches of 8 images
  batch_size: 8
  lr: 0.004
  threads: 1                         # 2 threads collapse on a shared 2-core CPU when another process takes a core
  out: data/models/deeplab_sim.ts
  run_dir: data/runs/segmenter
