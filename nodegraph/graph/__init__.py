"""The engine: port types, node declarations, graphs, files and evaluation.

It knows nothing of motion or pixels.
"""
