"""Real face photographs that ship inside common packages, with their mouths marked by hand.

No download: ``grace_hopper.jpg`` is in matplotlib's ``mpl-data/sample_data`` (matplotlib is
a dependency of swabd), ``astronaut.png`` in scikit-image's wheel (not a dependency:
:func:`load_photo` returns None without it). The marks were read off 7-8x enlargements with a
pixel grid (docs/position.md): the two mouth corners (iBUG 48 and 54), the top of the upper
lip and the bottom of the lower lip on the midline (iBUG 51 and 57), in pixels, x right, y
down; about 1 px uncertain on the astronaut, 2-3 px on Grace Hopper's thin closed lips.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

#: iBUG indices of the marked points, in the order of each photo's marks
MARKED_IBUG = (48, 54, 51, 57)

MOUTH_MARKS_PX: dict[str, tuple[tuple[float, float], ...]] = {
    # Eileen Collins (NASA, public domain), smiling with teeth showing
    "astronaut": ((203.0, 140.5), (244.0, 140.5), (223.0, 139.5), (223.0, 154.5)),
    # Grace Hopper (US Navy, public domain), lips closed
    "grace_hopper": ((231.0, 279.0), (300.0, 276.0), (264.0, 271.0), (265.0, 290.0)),
}


def load_photo(name: str) -> NDArray[np.uint8] | None:
    """The photograph as H x W x 3 RGB, or None if its package is not installed."""
    if name == "grace_hopper":
        import matplotlib.cbook
        from PIL import Image

        with Image.open(matplotlib.cbook.get_sample_data("grace_hopper.jpg")) as im:
            return np.asarray(im.convert("RGB"), dtype=np.uint8)
    if name == "astronaut":
        try:
            import skimage.data
        except ImportError:
            return None
        return np.asarray(skimage.data.astronaut(), dtype=np.uint8)
    raise KeyError(name)


def marks(name: str) -> NDArray[np.float64]:
    return np.array(MOUTH_MARKS_PX[name], dtype=float)


def mouth_centre(points: NDArray[np.float64]) -> NDArray[np.float64]:
    """The mouth's centre from the four marked points: the corners' mid-x and the lips'
    mid-y (the corners sit at the mouth line, so their y is not averaged in)."""
    return np.array([(points[0, 0] + points[1, 0]) / 2, (points[2, 1] + points[3, 1]) / 2])
