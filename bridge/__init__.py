"""MAVLink <-> Zenoh: one bridge per vehicle link (PX4 SITL conventions)."""
