"""Vehicle instances for SAVi: connected components of the occupancy, enlargement, and
colours kept consistent over time by overlap."""
from __future__ import annotations

import cv2
import numpy as np

from bevkit.raster.bev import _SHIFT, _fixed, apply, box_corners_xy

# 14 well-separated colours (RGB); index 0 of a SAVi image is the background.
PALETTE = np.array([
    [230, 25, 75], [60, 180, 75], [255, 225, 25], [0, 130, 200], [245, 130, 48], [145, 30, 180],
    [70, 240, 240], [240, 50, 230], [210, 245, 60], [250, 190, 212], [0, 128, 128], [220, 190, 255],
    [170, 110, 40], [255, 250, 200]], dtype=np.uint8)
PALETTE_WITH_BG = np.vstack([np.zeros((1, 3), np.uint8), PALETTE])

ENLARGE_METHODS = ("components", "boxes")
MIN_AREA = 200  # [px] components grow until they pass this (8 m^2 at 5 px/m)
MIN_BOX = (4.9, 2.12)  # [m] privileged variant: every box at least the CARLA car
_KERNEL = np.ones((3, 3), np.uint8)
_FIRST_PAD = 8  # [px] (a bicycle passes MIN_AREA after 4 dilations)


def components(occupancy: np.ndarray) -> tuple[int, np.ndarray]:
    """-> (count, labels (H, W) uint16 with 0 = background). (OpenCV's variant with stats
    costs several times more; the stats are only needed for the few small components.)"""
    n, labels = cv2.connectedComponents(occupancy, connectivity=8, ltype=cv2.CV_16U)
    return n - 1, labels


def enlarge_components(labels: np.ndarray, count: int, min_area: int = MIN_AREA,
                       max_iterations: int = 40) -> np.ndarray:
    """Dilate every component whose area is at most `min_area` until it passes it, one after
    another in label order. Grown pixels never take over another component's pixels."""
    area = np.bincount(labels[labels > 0], minlength=count + 1)
    small = np.flatnonzero(area[1:count + 1] <= min_area) + 1
    if not len(small):
        return labels
    out = labels.copy()
    for i in small.tolist():
        x, y, w, h = cv2.boundingRect((labels == i).view(np.uint8))
        if w == 0:
            continue
        # a window of _FIRST_PAD px around the component holds its growth but for the rare
        # component that needs more dilations; that one grows again in the widest window
        for pad in (_FIRST_PAD, max_iterations + 2):
            if _grow(labels, out, i, (y, y + h, x, x + w), int(area[i]), min_area, max_iterations, pad):
                break
    return out


def _grow(labels: np.ndarray, out: np.ndarray, i: int, box: tuple[int, int, int, int], size: int, min_area: int,
          max_iterations: int, pad: int) -> bool:
    """Grow component `i` of `labels` (`size` px, bounding box rows y0:y1, cols x0:x1) into
    the free pixels of `out`, within the box and `pad` px around it. After j dilations the
    component lies within j px of its box, so dilations up to the pad see all they would in
    the whole image; when growth would need more, nothing is written: -> False."""
    h, w = labels.shape
    y0, y1, x0, x1 = box
    window = slice(max(y0 - pad, 0), min(y1 + pad, h)), slice(max(x0 - pad, 0), min(x1 + pad, w))
    region = out[window]
    free = ((region == 0) | (region == i)).astype(np.uint8)
    mask = (labels[window] == i).astype(np.uint8)
    for step in range(max_iterations):
        if step == pad:
            return False
        grown = cv2.dilate(mask, _KERNEL) & free
        new = int(cv2.countNonZero(grown))
        if new == size:
            break  # boxed in by other vehicles or the image edge
        mask, size = grown, new
        if size > min_area:
            break
    region[mask.astype(bool)] = i
    return True


def box_instances(boxes: np.ndarray, m_world: np.ndarray, size: int) -> np.ndarray:
    """Privileged enlargement: each box (N, 5) world clamped to at least MIN_BOX, drawn as
    its own instance through the world -> pixel map `m_world`."""
    labels = np.zeros((size, size), np.uint16)
    if not len(boxes):
        return labels
    grown = boxes.copy()
    grown[:, 3] = np.maximum(grown[:, 3], MIN_BOX[0])
    grown[:, 4] = np.maximum(grown[:, 4], MIN_BOX[1])
    corners = apply(m_world, box_corners_xy(grown))
    for i, poly in enumerate(_fixed(corners), start=1):
        cv2.fillConvexPoly(labels, poly, min(i, 65535), lineType=cv2.LINE_8, shift=_SHIFT)
    return labels


class ColourTracker:
    """Gives each component a palette colour (1..14), reusing the colour of the previous
    frame's component that covers more than half of it; otherwise a random free colour.

    A frame with more components than colours cannot give each its own, and SAVi, binding its
    slots by colour, reads two vehicles of one colour as one slot spread over both: neither is
    an object then. With `centre` (the ego's pixel) the 14 nearest it get their own colours,
    kept from the frame before where they can, and the farther ones are left out of the SAVi
    image (colour 0): its 14 slots hold the 14 vehicles that matter most. Without it the random
    draws share colours wherever they fall (at the benchmark's density 2.5% of the frames
    hold more than 14 vehicles).
    """

    def __init__(self, seed: int, centre: tuple[float, float] | None = None):
        self.rng = np.random.default_rng([seed, 2654435761])
        self.centre = centre  # (col, row) [px]; None: no ranking, sharing falls where it falls
        self.prev_labels: np.ndarray | None = None
        self.prev_colours = np.zeros(1, np.uint8)  # label -> colour, [0] = background

    def assign(self, labels: np.ndarray, count: int) -> np.ndarray:
        """Labels (H, W) uint8 -> colours per label (count + 1,), [0] = 0."""
        if count == 0:
            self.prev_labels, self.prev_colours = labels, np.zeros(1, np.uint8)
            return self.prev_colours
        fg = labels > 0
        cur = labels[fg]  # (P,) the foreground pixels' labels
        kept = [0] * (count + 1)  # the colour each component could keep, 0 = none
        if self.prev_labels is None:
            area = np.bincount(cur, minlength=count + 1)
        else:
            kp = len(self.prev_colours)
            joint = np.bincount(cur.astype(np.intp) * kp + self.prev_labels[fg], minlength=(count + 1) * kp)
            joint = joint.reshape(count + 1, kp)  # (label, previous label) overlaps [px]
            area = joint.sum(axis=1)
            joint[:, 0] = 0  # overlap with the previous background does not count
            best = joint.argmax(axis=1)
            covers = (best > 0) & (joint[np.arange(count + 1), best] * 2 > area)
            kept = np.where(covers, self.prev_colours[best], 0).tolist()
        distinct = range(1, count + 1)  # label order: the frames that fit the palette are drawn as always
        if count > len(PALETTE) and self.centre is not None:
            distinct = self._nearest_first(np.nonzero(fg), cur, count, area)[:len(PALETTE)].tolist()  # the others stay 0
        chosen = [0] * (count + 1)
        used: set[int] = set()
        for c in distinct:
            if kept[c] and kept[c] not in used:
                chosen[c] = kept[c]
                used.add(kept[c])
        for c in distinct:
            if chosen[c] == 0:
                chosen[c] = int(self.draw([k for k in range(1, len(PALETTE) + 1) if k not in used]))
                used.add(chosen[c])
        colours = np.array(chosen, np.uint8)
        self.prev_labels, self.prev_colours = labels, colours
        return colours

    def draw(self, free: list[int]) -> int:
        """A colour for a component that keeps none: a random free one (any when none is free)."""
        # free[integers(len(free))] is the draw of rng.choice(free), at a fifth of its cost
        return free[self.rng.integers(len(free))] if free else self.rng.integers(1, len(PALETTE) + 1)

    def _nearest_first(self, pixels: tuple[np.ndarray, np.ndarray], cur: np.ndarray, count: int,
                       area: np.ndarray) -> np.ndarray:
        """Labels 1..count by their centroid's distance from `centre`, nearest first, from the
        foreground pixels (rows, cols) and their labels `cur`."""
        rows, cols = pixels
        n = np.maximum(area, 1)
        dy = np.bincount(cur, rows, minlength=count + 1) / n - self.centre[1]
        dx = np.bincount(cur, cols, minlength=count + 1) / n - self.centre[0]
        return 1 + np.argsort(np.hypot(dx, dy)[1:], kind="stable")
