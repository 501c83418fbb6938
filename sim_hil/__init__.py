"""The PyBullet world, scripted baselines, evaluation, simulated MAVLink vehicles and the SIL harness."""
