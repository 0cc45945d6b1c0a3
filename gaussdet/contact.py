"""Contact sheets: many views in one image, labelled."""

from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw


def contact_sheet(images: list[np.ndarray], labels: list[str] | None = None, cols: int | None = None,
                  thumb_width: int = 200) -> np.ndarray:
    """Tile [H, W, 3] uint8 images into one labelled sheet (uint8 [H', W', 3])."""
    if not images:
        raise ValueError("no images for the contact sheet")
    n = len(images)
    cols = cols or min(n, max(1, int(math.ceil(math.sqrt(n * 4 / 3)))))
    rows = int(math.ceil(n / cols))
    h0, w0 = images[0].shape[:2]
    tw = thumb_width
    th = max(1, int(round(h0 * tw / w0)))
    pad, label_h = 4, 14 if labels else 0
    sheet = Image.new("RGB", (cols * (tw + pad) + pad, rows * (th + label_h + pad) + pad), (30, 30, 30))
    draw = ImageDraw.Draw(sheet)
    for i, img in enumerate(images):
        r, c = divmod(i, cols)
        x, y = pad + c * (tw + pad), pad + r * (th + label_h + pad)
        sheet.paste(Image.fromarray(np.ascontiguousarray(img)).resize((tw, th), Image.BILINEAR), (x, y + label_h))
        if labels:
            draw.text((x + 2, y), labels[i][:40], fill=(230, 230, 230))
    return np.asarray(sheet)
