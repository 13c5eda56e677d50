"""The wire contract between the two sides: message schema (wire), color/depth codecs,
recordings of the wire stream, and ZeroMQ CURVE security.
"""
