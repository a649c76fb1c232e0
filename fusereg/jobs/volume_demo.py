"""``fusereg demo --volumes``: FUSE between the volumes of two Anny bodies whose truth is known.

Two seeded Anny bodies (other phenotypes, other poses) are filled with tets independently, and
every vertex of one gets its true position inside the other (carried through a reference volume
by skinning: :func:`fusereg.bench.volumes.generate_volume_dataset`). ``fusereg match-volumes``
then maps one onto the other (:func:`fusereg.jobs.match_volumes.match_volumes`) and the error is
measured against that truth, over the interior and the boundary.

The generated pair is kept under ``$FUSEREG_CACHE_DIR/volume_demo/`` by seed and settings (fTetWild
seeds itself from the system, so a new fill gives other meshes; keeping it makes a second run
reuse the flows too, and take seconds).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from fusereg.volume.tetrahedralize import TetrahedralizeConfig

__all__ = ["DEMO_TETS", "run_volume_demo"]

#: The default fill (coarser than the benchmark's bodies), so a fresh demo fills three solids quickly.
DEMO_TETS = TetrahedralizeConfig()


def demo_pair(seed: int = 0, config: TetrahedralizeConfig = DEMO_TETS, root: str | Path | None = None) -> Path:
    """The demo's two-body dataset folder (generated on first use, then reused)."""
    from fusereg.bench.volumes import generate_volume_dataset
    from fusereg.flow.cache import default_cache_dir

    tag = f"seed{seed}-e{config.edge_length_fac:g}-eps{config.epsilon:g}"
    root = Path(root) if root is not None else default_cache_dir() / "volume_demo" / tag
    if not (root / "meta.json").is_file():
        generate_volume_dataset(root, bodies=2, seed=seed, config=config)
    return root


def run_volume_demo(
    out_dir: str | Path, seed: int = 0, config=None, overrides: tuple = (), tets: TetrahedralizeConfig = DEMO_TETS, branches: int | None = 1
) -> dict:
    """Generate (or reuse) the pair, match it (``branches`` as for :func:`~fusereg.jobs.match_volumes.match_volumes`),
    and return summary.json's contents with the truth's errors."""
    from fusereg.bench.volumes import load_volume_dataset
    from fusereg.jobs.match_volumes import match_volumes

    root = demo_pair(seed, tets)
    data = load_volume_dataset(root)
    a, b = data.names[:2]
    result = match_volumes(
        root / f"{a}.vtu", root / f"{b}.vtu", root / "landmarks.json", out_dir, truth=root / "gt" / f"{a}__{b}.npy", config=config, overrides=overrides, branches=branches
    )
    return {**result.summary, "dataset": str(root), "tets": dataclasses.asdict(tets)}
