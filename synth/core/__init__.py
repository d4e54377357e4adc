"""The contracts every package reads: errors, the similarity transform, the camera and `camera.json`,
the closest-point surface, FDI numbers, mesh reading in millimetres, the dataset layout, safe names,
atomic file writes and the sRGB transfer curve. Nothing here imports the rest of the project.
"""
