# stages.town.yaml: K simulated drives labelled as one dataset (`make labels DATASET=town`).
# Everything not set here comes from `base` (stages.yaml, deep-merged: mappings merge key by
# key, any other value set here replaces the base's), so the stage parameters stay the same
# as the default dataset's. Errors name the file and line that set the key.
base: stages.yaml

dataset:
  name: sim-town                     # shards go to <paths.shards>/sim-town/
  sequences: []                      # other sequence dirs, if any (the simulated drives follow them)
  simulate:                          # synthetic drives `pipeline run` makes first where missing, in parallel on its Dask cluster
    root: data/raw/town              # drive <seed> goes to <root>/seed-<seed:03d>; calibration beside them in <root>
    seeds: {first: 1, count: 16}     # or a list: [1, 2, 5]; a seed makes a different town, route and traffic
    seconds: 50                      # drive length (null = the preset's)
    preset: default                  # default | small | tiny

train:
  run_name: town
  max_steps: 5000                    # a fixed budget (~0.2 s per step of 4 crops of 160 px at 1 thread): ~20 min on this
                                     # CPU; model.learning_curve gives every variant this budget too (1500 steps of whole
                                     # samples before crops and lr 0.016, the same CPU: test vs truth 0.166 -> 0.243, README)
