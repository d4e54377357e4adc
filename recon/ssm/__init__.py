"""recon.ssm: the statistical shape model stage (library, preparation, NICP + PCA build, quality).

Stages: `library` (homologous teeth of one type), `normalize` (the seed paper's template-construction
pose, scale and occlusal point set), `prepare` (normalise, occlusal subset, FPS, Poisson), `build`
(reference, NICP, PCA, vertex stability), `model` (the SSM and its file), `quality` (compactness,
generalisation, specificity, correspondence error against known truth), `fit` (the real-population
SSM fitted to a mesh by a similarity and bounded modes).
"""

from recon.ssm.build import BuildOptions, BuildResult, SSMBuildWarning, build_ssm
from recon.ssm.library import Library, LibraryMember, load_library
from recon.ssm.model import SSM, load_ssm, save_ssm, ssm_from_real

__all__ = ["BuildOptions", "BuildResult", "Library", "LibraryMember", "SSM", "SSMBuildWarning",
           "build_ssm", "load_library", "load_ssm", "save_ssm", "ssm_from_real"]
