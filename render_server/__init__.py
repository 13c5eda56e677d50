"""Render server: ingests every camera pair's stream into a dual buffer and shows the
person from any viewpoint with the OpenGL relief renderer, steered by a wheel.
"""
