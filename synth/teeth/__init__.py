"""Teeth sources: procedural crowns, samples of a real-population SSM, and teeth from IOS files.

Every source yields `Tooth` objects (a mesh in the tooth's local frame, mm, plus the parameters that
made it) for an FDI number and a seed. Modules: `base` (`Tooth`, the `TeethSource` interface),
`sources` (`source_from_spec`: 'procedural', 'ssm:PATH' or 'ios:PATH' to a source), `procedural`,
`ssm` (`SSMSource`), `files` (`IOSSource`), `jaw` (reading labelled jaw scans), `jaw_frame` (the arch
frame and tooth extraction), `cap` (closing open boundaries), `sheet` (contact sheets). Import names
from those modules.
"""

__all__: list[str] = []
