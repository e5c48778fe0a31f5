"""The teletrack ground station: live view and target selection for the on-board tracker, and
post-flight review of its MCAP logs (``groundstation run`` / ``groundstation review``)."""
