"""Capture client: one process per camera pair.

capture (sources) -> trigger sync -> rectify -> blue-screen matte -> filter-based stereo
-> post-processing -> relief height -> encode -> ZeroMQ stream to the render server.
"""
