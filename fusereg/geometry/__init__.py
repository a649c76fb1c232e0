"""Geometry on plain arrays: mesh combinatorics (:mod:`~fusereg.geometry.topology`), normals and
gradients (:mod:`~fusereg.geometry.differential`), closed-form alignment
(:mod:`~fusereg.geometry.alignment`)."""
