"""A procedural rubble-like ground image: slabs, bricks and gravel at several scales on a shaded ground.

    python -m hil.camera.rubble examples/ground-paper.jpg --extent -28 -17 28 31 --pixel 0.02

writes the example site's ground image (a fixed seed: the same file every time). Features at every scale from
metres to a few pixels give a camera at any height something to register on.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import cv2
import numpy as np

# Debris: (count per 100 m^2, side range in metres) from slabs down to gravel.
_DEBRIS = ((2.0, (1.0, 3.0)), (40.0, (0.15, 0.5)), (600.0, (0.03, 0.1)))


def _fractal_noise(rows: int, cols: int, rng: np.random.Generator, octaves: int = 7) -> np.ndarray:
    """Noise in [0, 1] with equal weight per octave, from coarse (a few cells) to about one pixel."""
    total = np.zeros((rows, cols), np.float32)
    for octave in range(octaves):
        cells = 4 * 2**octave
        coarse = rng.random((max(2, rows * cells // max(rows, cols)), cells)).astype(np.float32)
        total += cv2.resize(coarse, (cols, rows), interpolation=cv2.INTER_CUBIC)
    total -= total.min()
    return total / max(float(total.max()), 1e-9)


def rubble_image(cols: int, rows: int, pixel_m: float, seed: int = 17) -> np.ndarray:
    """A colour (rows, cols, 3) uint8 ground image of rubble at ``pixel_m`` metres per pixel."""
    rng = np.random.default_rng(seed)
    shade = _fractal_noise(rows, cols, rng)
    image = np.dstack([90 + 90 * shade, 85 + 80 * shade, 75 + 70 * shade]).astype(np.float32)
    area_m2 = cols * rows * pixel_m**2
    for density, (low_m, high_m) in _DEBRIS:
        for _ in range(int(density * area_m2 / 100.0)):
            centre = rng.uniform([0, 0], [cols, rows])
            half = 0.5 * rng.uniform(low_m, high_m, 2) / pixel_m
            angle = rng.uniform(0.0, math.pi)
            rotation = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
            corners = (np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half) @ rotation.T + centre
            tone = rng.uniform(40, 230) * np.array([1.0, rng.uniform(0.85, 1.0), rng.uniform(0.7, 1.0)])
            cv2.fillPoly(image, [np.round(corners * 16).astype(np.int32)], tone.tolist(), cv2.LINE_AA, shift=4)
    image *= (0.75 + 0.5 * _fractal_noise(rows, cols, rng))[..., None]  # dust and shadow over the debris
    return np.clip(image, 0, 255).astype(np.uint8)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("output", type=Path, help="the image file to write (.jpg or .png)")
    parser.add_argument("--extent", type=float, nargs=4, default=[-28.0, -17.0, 28.0, 31.0],
                        metavar=("X_MIN", "Y_MIN", "X_MAX", "Y_MAX"), help="site metres (default: the example's)")
    parser.add_argument("--pixel", type=float, default=0.02, help="metres per pixel (default 0.02)")
    parser.add_argument("--seed", type=int, default=17)
    parser.add_argument("--quality", type=int, default=88, help="JPEG quality (default 88)")
    args = parser.parse_args(argv)
    x_min, y_min, x_max, y_max = args.extent
    image = rubble_image(round((x_max - x_min) / args.pixel), round((y_max - y_min) / args.pixel), args.pixel,
                         args.seed)
    if not cv2.imwrite(str(args.output), image[..., ::-1].copy(), [cv2.IMWRITE_JPEG_QUALITY, args.quality]):
        raise SystemExit(f"cannot write {args.output}")
    print(f"wrote {args.output}: {image.shape[1]} x {image.shape[0]} px, {args.output.stat().st_size:,} bytes")


if __name__ == "__main__":
    main()
