"""File formats: EXR/PNG image sequences, and the tracks, skeleton, pivots and poses files."""
