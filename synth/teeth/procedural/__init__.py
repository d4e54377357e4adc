"""Procedural teeth source: anatomical premolar and molar crowns, seeded, from dental-anatomy tables.

Stages: `anatomy` (per-type cusp, groove and ridge tables; sampling one individual), `surface` (the
crown as an implicit solid meshed by marching cubes), `crown` (local frame, mirroring, the source).
"""

from synth.teeth.procedural.anatomy import SUPPORTED_TEETH
from synth.teeth.procedural.crown import ProceduralSource, procedural_crown, sample_crown_params

__all__ = ["ProceduralSource", "procedural_crown", "sample_crown_params", "SUPPORTED_TEETH"]
