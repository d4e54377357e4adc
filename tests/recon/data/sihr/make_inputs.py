"""Write the SIHR test inputs: linear RGB in [0, 1] as 16-bit PNG (value = round(65535 * linear)).

    toothbench generate test_small --out /tmp/hl_ds --n 2 --seed 5
    .venv/bin/python tests/recon/data/sihr/make_inputs.py /tmp/hl_ds

- ``tooth_a.png``: 64x48 crop of sample 000000's image.png around mask.png's bounding box.
- ``tooth_b.png``: 80x60 crop of sample 000001, likewise.
- ``chromatic.png``: 64x48 synthetic dichromatic image: four coloured diffuse patches under smooth
  shading plus three white Gaussian specular lobes (linear RGB, clipped at 1).

The tooth crops are the 8-bit sRGB renders decoded to linear RGB (`srgb_to_linear`, as the lab's
methods do with ``linear=True``).
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from recon.highlight_methods._common import srgb_to_linear

HERE = Path(__file__).resolve().parent


def _tooth_crop(dataset: Path, sample: str, width: int, height: int) -> np.ndarray:
    folder = dataset / "samples" / sample
    image = cv2.imread(str(folder / "image.png"), cv2.IMREAD_COLOR)[..., ::-1]
    mask = cv2.imread(str(folder / "mask.png"), cv2.IMREAD_UNCHANGED) > 0
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    cy, cx = (rows[0] + rows[-1]) // 2, (cols[0] + cols[-1]) // 2
    top, left = cy - height // 2, cx - width // 2
    return srgb_to_linear(image[top:top + height, left:left + width]).astype(np.float64)


def chromatic(width: int = 64, height: int = 48) -> np.ndarray:
    """(height, width, 3) float64 linear RGB: coloured diffuse patches plus white specular lobes."""
    yy, xx = np.mgrid[:height, :width].astype(np.float64)
    colours = np.array([(0.8, 0.2, 0.15), (0.25, 0.7, 0.2), (0.2, 0.35, 0.8), (0.75, 0.65, 0.15)])
    albedo = colours[(yy >= height / 2).astype(int) * 2 + (xx >= width / 2).astype(int)]
    shade = 0.45 + 0.25 * np.cos((xx / width - 0.45) * 2.2) * np.cos((yy / height - 0.5) * 2.0)
    lobe = np.zeros((height, width))
    for cy, cx, s, peak in ((14, 18, 3.0, 0.5), (33, 44, 4.0, 0.4), (25, 31, 2.5, 0.35)):
        lobe += peak * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))
    return np.clip(shade[..., None] * albedo + lobe[..., None], 0.0, 1.0)


def write_png16(path: Path, linear: np.ndarray) -> None:
    coded = np.rint(np.clip(linear, 0.0, 1.0) * 65535).astype(np.uint16)
    cv2.imwrite(str(path), coded[..., ::-1])


def main(argv: list[str]) -> int:
    dataset = Path(argv[0])
    out = HERE / "inputs"
    out.mkdir(exist_ok=True)
    write_png16(out / "tooth_a.png", _tooth_crop(dataset, "000000", 64, 48))
    write_png16(out / "tooth_b.png", _tooth_crop(dataset, "000001", 80, 60))
    write_png16(out / "chromatic.png", chromatic())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
