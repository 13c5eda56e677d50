"""The application shell: the ``relief`` console script, the demo, process launchers,
key generation, and the benches that drive both sides. The only part of ``common`` that
may import ``capture_client`` and ``render_server`` (tests/test_layering.py).
"""
