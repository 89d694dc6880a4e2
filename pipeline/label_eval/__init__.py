"""``python -m pipeline evaluate-labels``: the weak labels the stages wrote, scored against
the simulator's truth, and the ablations that run the engine once per design choice. A tool
above the engine (it runs the engine), so it lives beside it, not among the stages:

- ``evaluate``:  the polar scores (strict and tolerant) and the command
- ``audit``:     the strong-return audit and the stacked (Cartesian) samples' scores
- ``ablations``: each design choice switched off, through the engine
- ``report``:    the tables it prints and its figure
"""
