"""fusereg: register 3D human scans to body models and match shapes with FUSE flows."""

__version__ = "0.1.0"
