"""Published highlight-removal methods, registered by name (`recon.highlight_methods.registry`).

- ``yang2010``: bilateral filtering of the maximum chromaticity (Yang, Wang & Ahuja, ECCV 2010).
- ``shen2013``: modified specular-free image and intensity ratio (Shen & Zheng, Appl Opt 2013).
- ``shen2008``: per-pixel dichromatic least squares with body-colour selection (Shen et al., Pattern
  Recognition 2008).
- ``command``: an external program, image in, image out (`recon.highlight_methods.command`).

All three published methods rest on the dichromatic model with a white light and are close to
ill-posed on near-white enamel: under a white LED its diffuse and specular chromaticities almost
coincide. Run on a rendered wet tooth, the published MATLAB implementations (`../shared/reference/SIHR`)
left the highlights in place, blackened the tooth or punched dark holes where the highlights were; fed
linear RGB (what they assume) some improved, yet none came closer to the diffuse ground truth than the
untouched input. Hence also methods that do not rely on chromaticity (`recon.highlight`: detection
plus inpainting). The tests in tests/recon/test_highlight_methods.py check each where its assumptions
hold and measure it on enamel.
"""

from recon.highlight_methods import command, registry, shen2008, shen2013, yang2010  # noqa: F401  (register)

__all__ = ["registry", "yang2010", "shen2013", "shen2008", "command"]
