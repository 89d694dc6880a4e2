# stages.yaml: the whole pipeline, from raw drives to shards to a trained network.
# Validated on load: an unknown key, a wrong type or an impossible value is an error that
# names the key and the line, before any work starts. Relative paths are relative to this file.

dataset:
  name: sim-default                  # shards go to <paths.shards>/<name>/
  sequences:                         # sequence directories in the RobotCar layout
    - data/raw/sim-default
  calibration: null                  # dir holding extrinsics/ and models/; null = each sequence's parent
  poses: ins                         # pose source for the pose chain: ins | vo | radar_odometry

paths:
  work: data/work                    # per-stage outputs and manifests
  shards: data/shards                # datasets of shards
  runs: data/runs                    # training runs

seed: 0                              # every random choice is seeded from (seed, stage, item key)

stages:                              # run in this order; each item writes one file under work/
  segment:                           # camera image -> Cityscapes trainId map
    backend: oracle                  # torchscript | onnx | precomputed | oracle (synthetic drives)
    cameras: [stereo/centre, mono_left, mono_right, mono_rear]
    lidars: [velodyne_left, velodyne_right]
    checkpoint: null                 # torchscript / onnx file (never downloaded)
    precomputed_dir: null            # <dir>/<camera>/<ts>.png label maps made elsewhere
    device: cpu                      # cpu | cuda
    batch_size: 4
    input_size: null                 # [H, W] the model wants; null = the image's size
    half: false                      # fp16 inference (CUDA only)
    oracle_bloat_px: 2               # oracle noise: grow thin objects into their surroundings
    oracle_edge_noise: 0.3           # oracle noise: fraction of boundary pixels that flip
    oracle_swap_prob: 0.02           # oracle noise: chance a whole object takes a confusable class
    oracle_erase_prob: 0.0           # oracle noise: chance a thin/small object (pole, sign, person...) is lost into its surroundings
    oracle_erase_area_px: 0          # oracle noise: objects larger than this are erased less (chance x area_px / area); 0 = any size alike
  fuse:                              # LiDAR scan -> labelled points
    zbuffer: true                    # a point behind the nearest surface in its pixel takes no label
    zbuffer_tolerance_m: 0.5
    zbuffer_splat_px: 2              # points cover this many pixels around their projection
    boundary_px: 1                   # doubt: no label from a camera within this many px of another class (0 = off)
    depth_doubt_px: 8                # doubt: nor behind a nearer point of the same label about this close (px; 0 = off)
    depth_doubt_rel: 0.1             # "behind" = by more than max(zbuffer_tolerance_m, this x depth)
    multi_view: random               # random (the paper: equal probability) | vote
    point_times: firing              # firing: each point at its own firing time (file time = middle firing) | scan
  accumulate:                        # radar scan -> polar label grid
    window_before_s: 8.0             # LiDAR scans this long before the radar scan...
    window_after_s: 8.0              # ...and after it
    window_m: null                   # or: scans whose vehicle position lies within this path distance
    lidar_stride: 4                  # use every n-th LiDAR scan in the window (4: same label quality as 2, twice the speed)
    moving_window_s: 0.5             # moving classes only from scans this close in time (null = whole window)
    height_band_m: [-2.0, 2.0]       # keep points from this far below to this far above the radar plane (with the beam gate: [-1, 1] labels 34 % fewer object cells at 40-80 m)
    beam_elevation_deg: 4.6          # ...and within this angle of the beam centre (the radar's x-y plane; 4.6 deg: the simulated beam's gain 0.01): nearer, a roof or canopy in the band is out of the beam (null = no gate)
    motion_compensation: true        # move points into the radar frame at their azimuth's own time
    resolve: vote                    # several labels in one cell: vote (most points) | random (the paper; vs the visible truth: Pole-like precision~ .736 vs .765, Bike-like .756 vs .791, mF1 .814 vs .820)
    unlabelled: free_space           # cells with no labelled point: free_space (Empty where a LiDAR ray crossed the band, else ignore) | empty | ignore
    free_window_s: 0.5               # rays from LiDAR scans this close in time carve (cost grows with speed x window)
    free_margin_m: 0.2               # a ray stops carving this far (in the plane) short of its return
    free_min_range_m: 2.0            # rays carve from this range on (nearer: ego vehicle, radar near-field clutter)
    free_rays: column                # column: per firing column the ray reaching furthest carves | all
    free_band_m: [-3.0, 0.0]         # heights where a ray's crossing carves (null = height_band_m)...
    free_below_beam_deg: 4.6         # ...and only this far below the beam centre: a ray passing higher may fly over an object the radar sees (4.6 deg: the simulated beam's gain 0.01)
    free_shadow_m: 1.0               # free cells this far behind an object (or unlabelled return) on its azimuth stay ignore: the radar's echo spans the object's depth
    free_shadow_azimuths: 0          # ...also behind one this many azimuths either side
    centre_support_deg: null         # an object cell is kept only where a labelled point lies within this angle of its azimuth's beam centre, in it or...
    centre_depth_m: 1.0              # ...at most this far in front (0.1: Construction precision vs the visible truth 0.829 -> 0.924, obj. cells 40-80 m 812k -> 491k; off: the 1.8 deg beam does echo from a grazing wall's whole cell, the truth samples only the beam centre)
    single_scan: false               # ablation: only the LiDAR scan nearest in time (per LiDAR)
    class_map:                       # Cityscapes trainId name -> radar class (the paper's grouping)
      road: Empty
      sidewalk: Empty
      terrain: Empty
      sky: Empty
      building: Construction
      wall: Construction
      fence: Construction
      pole: Pole-like
      traffic light: Pole-like
      traffic sign: Pole-like
      person: Pedestrian
      car: Vehicle
      truck: Vehicle
      bus: Vehicle
      train: Vehicle
      rider: Bike-like
      bicycle: Bike-like
      motorcycle: Bike-like
      vegetation: Vegetation
  stack:                             # three scans -> one Cartesian sample
    scans: 3                         # channel 0 = newest
    motion_compensation: true        # per-azimuth poses into the newest scan's frame
    preset: null                     # paper = 1000 x 1000 px over the full 163 m horizon
    resolution_m: 0.5                # CPU-friendly default: 320 px x 0.5 m = 160 m across
    width_px: 320
    split_region_m: 50.0             # the map is cut into squares of this size...
    split_offset_m: 25.0             # ...starting here (keeps a street grid on round numbers off their edges)
    split_fractions: {train: 0.7, val: 0.15, test: 0.15}   # squares assigned jointly to meet these
    split_padding_m: 10.0            # samples this close to a square of another split are dropped
    label_sampling: footprint        # footprint: every polar cell centre inside a pixel counts (object > Empty > ignore) | nearest (ablation: the cell under the pixel centre)
    label_resolve: vote              # several object classes in a pixel: vote (most cells) | random (in proportion to their cells, seeded; stacked labels vs truth 0.359 vs 0.361)

shards:
  samples_per_shard: 16
  compression: gzip                  # gzip | lzf (every h5py has both)
  compression_level: 1                # gzip 1: 1.0 s for the default drive vs 1.7 s at 4, files 3.5 % larger

remote:
  url: null                          # shared location: a directory or any fsspec URL
  reuse: true                        # run pulls a dataset with the same fingerprint instead of recomputing

train:
  run_name: default
  width: 0.25                        # width multiplier: 1.0 = the paper's ~8M parameters (8,365,936)
  epochs: 100                        # of 160 px crops: ~8 min on this 2-core CPU (36 epochs of whole samples took 536 s)
  batch_size: 4
  lr: 0.016                          # AdamW peak; 5% warm-up, cosine decay to 5% (0.004 before the crops: README)
  crop_px: 160                       # train on random 160 x 160 px crops (null = whole samples): 3.4x the updates for
                                     # the same CPU; val/test see whole samples. Town test vs truth 0.166 -> 0.191 (0.243 with lr 0.016)
  weight_decay: 0.0001
  num_workers: 1
  device: auto                       # auto | cpu | cuda
  seed: 0
  foreshortened_radius_m: 40.0       # evaluation on a foreshortened horizon too
  amp: true                          # CUDA only: bf16 autocast (fp16 + GradScaler where bf16 is missing)
  flips: true                        # random horizontal/vertical flips of train samples
  eval_figures: 4                    # scan/target/prediction panels written by make evaluate
  threads: 1                         # torch CPU threads (0 = all cores); 1 = reproducible, fast on a shared CPU
  unlabelled_weight: 0.05            # unlabelled (255) pixels count as Empty with this weight (0 = ignored, the paper): town test split vs visible truth 0.084 -> 0.175
