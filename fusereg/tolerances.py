"""Numerical tolerances, named in one place (as trimesh keeps its own in ``trimesh.tol``).

Each guards one kind of degenerate case; modules import the name, so a change here reaches every
use. Settings a user tunes (steps, radii, limits) live in the config dataclasses instead.
"""

#: A length, norm or ratio denominator below this is zero: guards normalizing vectors and
#: dividing by a span, a distance or a best score (metres or unitless, as the quantity is).
TINY = 1e-12

#: The smallest guard: keeps a division finite without changing any non-degenerate result
#: (the virtual scanner's ray-triangle determinants).
NONZERO = 1e-300

#: A direction shorter than this is undefined (a mean normal of a closed surface, a camera's
#: front from the hands, a joint's rotation axis, a skinning transform's determinant).
DIRECTION = 1e-9

#: Gram determinants and squared edge lengths below this make a triangle degenerate when a
#: point is projected onto it (m^4 and m^2 for bodies in metres).
DEGENERATE_GRAM = 1e-18

#: Twice a triangle's area, and a vertex's summed area, below this are treated as zero when
#: gradients are assembled (m^2).
AREA = 1e-20

#: Floor of a standardization's spread: a constant embedding column is centred, not divided by 0.
STD_FLOOR = 1e-8

#: Points closer than this fraction of the bounding box's largest side are one point when a
#: mesh is welded.
WELD = 1e-9
