"""RSS-Net label pipeline: Oxford Radar RobotCar drives in, sharded HDF5 radar labels out."""

__version__ = "0.1.0"
