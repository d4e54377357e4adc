"""Published highlight-removal methods, registered by name (`recon.highlight_methods.registry`).

Named for a paper only where they reproduce its reference implementation (the SIHR toolbox, to
>= 40 dB PSNR on tests/recon/data/sihr; the README's highlight section has the table):

- ``yang2010``: bilateral filtering of the maximum chromaticity (Yang, Wang & Ahuja, ECCV 2010).
- ``shen2013``: modified specular-free image and intensity ratio (Shen & Zheng, Appl Opt 2013).
- ``shen2009``: modified specular-free image and one scale factor (Shen & Cai, Appl Opt 2009).
- ``shen2008``: chromaticity-based body colours and least squares (Shen et al., Pattern Recognition
  2008).
- ``akashi2016``: sparse non-negative matrix factorisation (Akashi & Okatani, CVIU 2016).
- ``yamamoto2019``: high-emphasis filter and similarity function, over another method (Yamamoto &
  Nakazawa, ITE Trans MTA 2019).
- ``tan2005``: specular-free image, logarithmic differentiation and the specular-to-diffuse mechanism
  (Tan & Ikeuchi, TPAMI 2005).
- ``yoon2006``: ratios of neighbours in the specularity-invariant two-band image (Yoon, Choi &
  Kweon, ICIP 2006; SIHR's column-end skip corrected, its module docstring says how).

Tuned for enamel, each docstring saying what changed versus the paper: ``yang2010-enamel``,
``shen2013-enamel``, ``dichromatic-lsq`` (per-pixel least squares over k-means body colours; listed
as ``shen2008`` before it was compared with the reference).

- ``command``: an external program, image in, image out (`recon.highlight_methods.command`).

All the published methods rest on the dichromatic model with a white light and are close to
ill-posed on near-white enamel: under a white LED its diffuse and specular chromaticities almost
coincide. Run on a rendered wet tooth, the published MATLAB implementations (`../shared/reference/SIHR`)
left the highlights in place, blackened the tooth or punched dark holes where the highlights were; fed
linear RGB (what they assume) some improved, and only Shen 2009 (on the tooth crop) and Akashi 2016
(on a highlight-rich crop) came closer to the diffuse ground truth than the untouched input. Hence
also methods that do not rely on chromaticity (`recon.highlight`: detection plus inpainting). The
tests in tests/recon/test_highlight_methods.py check each against the reference, where its
assumptions hold, and measure it on enamel.
"""

from recon.highlight_methods import (  # noqa: F401  (register)
    akashi2016,
    command,
    dichromatic_lsq,
    registry,
    shen2008,
    shen2009,
    shen2013,
    tan2005,
    yamamoto2019,
    yang2010,
    yoon2006,
)

__all__ = ["registry", "yang2010", "shen2013", "shen2008", "command", "shen2009", "akashi2016",
           "yamamoto2019", "dichromatic_lsq", "tan2005", "yoon2006"]
