"""Shared layer of the relief system: what both the capture clients and the render server import.

Scene/config model, rig geometry, wire schema and codecs, errors, clocks, benchmark
records and the synthetic ground-truth scene. Nothing here imports ``capture_client`` or
``render_server`` except the application shell ``common.app`` (the ``relief`` console
script, the demo, launchers and the benches that drive both sides), which the sides never
import (``tests/test_layering.py``).
"""
