"""Terrain profiling from a stereo rig (thesis chapter 7).

Pure algorithms (no Prefect, no store paths), one topic per module: dense stereo point clouds,
the registration chain, the structured inverse-distance grid, detrending, and road metrics
(profiles, PSD and ISO 8608 class, IRI, OpenCRG). The stages are in ``tasks.terrain_*``.
"""
