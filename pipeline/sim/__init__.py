"""The synthetic drive: a procedural town (world.py), an ego route (route.py), sensor models
(radar.py and lidar.py over raycast.py, camera.py over raster.py) and the writer of a whole
RobotCar-format sequence with ground truth (drive.py: ``simulate(out, preset, seconds, seed,
lidar_png, progress) -> Path``); CLI in cli.py (``python -m pipeline simulate``). The package
imports nothing itself, so its modules import each other without a cycle through it."""
