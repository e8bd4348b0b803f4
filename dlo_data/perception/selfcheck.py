"""Self-checks of a traced rope against what a rope must look like, so a wrong state is not ok.

A grain stripe of about the rope's length once passed every check and was stored as `ok`
(issue 22, point 1). Two measurements catch what the traversal and length checks cannot:

- flat share: the chain's points whose measured surface lies in the table plane. A lying rope's
  top is 2 r above the table, a stripe or stain is at 0; below r counts as flat.
- width ratio: the mask's width along the chain over the rope's width in pixels at that depth
  (2 r f / z). A merged blob, a shadow or a strip of texture has the wrong width.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dlo_data.perception.camera import CameraModel
from dlo_data.perception.lift3d import LiftedChain
from dlo_data.perception.numeric import median


@dataclass
class ChainChecks:
    flat_share: float  # of chain points with measured depth, share at table height
    width_ratio: float  # median mask width / expected rope width (1 = as expected)


def check_chain(uv: np.ndarray, tags: np.ndarray, lifted: LiftedChain, mask: np.ndarray,
                camera: CameraModel, radius_m: float,
                box: tuple[int, int, int, int] | None = None) -> ChainChecks:
    """The two checks of the module docstring; `box` (x, y, w, h) is the mask's bounding box
    where the segmenter knows it (`Segmentation.box`)."""
    from dlo_data.perception._deps import require

    cv2 = require("cv2", "opencv-python-headless")
    flat_share = 0.0
    if lifted.surface_m is not None:
        seen = np.isfinite(lifted.surface_m)
        if seen.sum() >= 10:
            flat_share = float((lifted.surface_m[seen] < radius_m).mean())
    plain = tags == -1  # not at a crossing (wider there) nor bridged (no mask)
    width_ratio = 1.0
    if plain.sum() >= 10 and box is None:
        m8 = mask.view(np.uint8) if mask.dtype == np.bool_ and mask.flags.c_contiguous \
            else mask.astype(np.uint8)
        box = cv2.boundingRect(m8)  # the mask's box, one pass (no index arrays)
    if plain.sum() >= 10 and box is not None and box[2] > 0:  # an empty mask has w == 0
        c0, r0, bw, bh = box
        r1, c1 = r0 + bh + 1, c0 + bw + 1
        dt = cv2.distanceTransform(mask[r0:r1, c0:c1].astype(np.uint8), cv2.DIST_L2, 3)
        u = np.clip(np.round(uv[plain, 0]).astype(int) - c0, 0, dt.shape[1] - 1)
        v = np.clip(np.round(uv[plain, 1]).astype(int) - r0, 0, dt.shape[0] - 1)
        # the distance transform at the centre underestimates by half a pixel
        measured = 2 * dt[v, u] + 1.0
        _, z = camera.project(lifted.points[plain])
        expected = 2 * radius_m * 0.5 * (camera.fx + camera.fy) / np.maximum(z, 1e-3)
        width_ratio = float(median(measured / expected))
    return ChainChecks(flat_share, width_ratio)
