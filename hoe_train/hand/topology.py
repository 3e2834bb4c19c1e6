"""MANO topology of the 16-link ellipsoid hand: link names, parents, levels and joint orders.

Links follow MANO's 16 joints (../shared/reference/formats.md): link k starts at MANO joint k.
    0 palm (rooted at the wrist), 1-3 index, 4-6 middle, 7-9 pinky, 10-12 ring, 13-15 thumb.
In the 17-ellipsoid state of paper Eq. 2, ellipsoid 0 is the object and ellipsoid k + 1 is hand
link k, so ``state.centres[:, 1:]`` are the hand links in MANO order.
"""

from __future__ import annotations

__all__ = [
    "LINK_NAMES",
    "PARENTS",
    "N_LINKS",
    "N_ELLIPSOIDS",
    "OBJECT",
    "LEVELS",
    "FINGERS",
    "MCP_LINKS",
    "TIP_LINKS",
    "OPENPOSE_FROM_MANO21",
    "OPENPOSE_NAMES",
    "ADJACENT_PAIRS",
]

LINK_NAMES: tuple[str, ...] = (
    "palm",
    "index1", "index2", "index3",
    "middle1", "middle2", "middle3",
    "pinky1", "pinky2", "pinky3",
    "ring1", "ring2", "ring3",
    "thumb1", "thumb2", "thumb3",
)  # fmt: skip
PARENTS: tuple[int, ...] = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)
N_LINKS = 16
N_ELLIPSOIDS = 17  # object + 16 hand links (paper Eq. 2)
OBJECT = 0  # index of the object ellipsoid in the 17-ellipsoid state

# Links grouped by depth below the palm; every parent sits in the level before its children,
# so forward kinematics runs as three vectorised steps.
LEVELS: tuple[tuple[int, ...], ...] = ((1, 4, 7, 10, 13), (2, 5, 8, 11, 14), (3, 6, 9, 12, 15))
# Finger chains (proximal to distal) in MANO order: index, middle, pinky, ring, thumb.
FINGERS: dict[str, tuple[int, int, int]] = {
    "index": (1, 2, 3),
    "middle": (4, 5, 6),
    "pinky": (7, 8, 9),
    "ring": (10, 11, 12),
    "thumb": (13, 14, 15),
}
MCP_LINKS: tuple[int, ...] = (1, 4, 7, 10, 13)  # the links attached to the palm
# Distal links whose far pole is a fingertip, in the tip order of the 21 MANO+tips joints:
# 16 thumb, 17 index, 18 middle, 19 ring, 20 pinky.
TIP_LINKS: tuple[int, ...] = (15, 3, 6, 12, 9)

# 21 keypoints in OpenPose order (wrist, then thumb, index, middle, ring, little, base to tip)
# taken from the 16 MANO joints followed by the five tips above.
OPENPOSE_FROM_MANO21: tuple[int, ...] = (
    0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20,
)  # fmt: skip
OPENPOSE_NAMES: tuple[str, ...] = (
    "wrist",
    "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip",
    "index_mcp", "index_pip", "index_dip", "index_tip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_tip",
    "ring_mcp", "ring_pip", "ring_dip", "ring_tip",
    "little_mcp", "little_pip", "little_dip", "little_tip",
)  # fmt: skip

# Hand links that share a joint and so touch by construction, as (parent, child) link indices.
ADJACENT_PAIRS: tuple[tuple[int, int], ...] = tuple((p, k) for k, p in enumerate(PARENTS) if p >= 0)
