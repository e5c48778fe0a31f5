"""Thin I/O at the edges: MAVLink, tlog and recording readers, camera, downlink, MCAP.

Foreign types (pymavlink messages, capture handles) stop here; the core sees only
:mod:`onboard.core.types` values.
"""
