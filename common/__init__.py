"""Shared layer of the relief system: what both the capture clients and the render server import.

Scene/config model, rig geometry, wire schema and codecs, errors, clocks, benchmark
records and the synthetic ground-truth scene. Nothing here imports ``capture_client`` or
``render_server``; the ``relief`` console script (``common.app.cli``) reaches them lazily.
"""
