"""The four stages of the label pipeline, one module each (the stage_api contract):

- ``segment``    camera image  -> Cityscapes trainId map (.png); backends in ``segmenters``
- ``fuse``       LiDAR scan    -> labelled points (.npz): pose chain, projection, z-buffer
- ``accumulate`` radar scan    -> polar label grid (.npz): window of fused scans, per-azimuth poses
- ``stack``      3 radar scans -> one Cartesian training sample (.npz) with its split

Pure array algorithms live beside them (``projection``, ``binning``, ``oracle``, ``splits``)
so they can be tested on synthetic arrays. The engine (``pipeline.engine``) runs them;
``pipeline.label_eval`` scores their labels against the simulator's truth.
"""
