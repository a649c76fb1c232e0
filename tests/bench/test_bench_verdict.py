"""fusereg.bench.verdict: right and planted wrong labellings mapped, judged without truth, scored with it."""

import dataclasses
import json

import numpy as np
import pytest

from fusereg.bench.verdict import PLANTINGS, PermutedFlow, VerdictBenchOptions, format_verdict_table, plant, run_verdict_benchmark
from fusereg.dataset import load_dataset
from fusereg.errors import ConfigError
from fusereg.flow.config import ODEConfig
from fusereg.landmarks.format import HUMAN_LANDMARKS, Landmarks


def test_a_planting_gives_each_name_another_landmarks_point():
    lm = Landmarks(HUMAN_LANDMARKS, np.arange(5) * 10)
    mirrored = plant(lm, PLANTINGS["mirror"])
    where = dict(zip(lm.names, lm.indices))
    swapped = {"left_hand": "right_hand", "right_hand": "left_hand", "left_foot": "right_foot", "right_foot": "left_foot"}
    assert {n: int(i) for n, i in zip(mirrored.names, mirrored.indices)} == {n: int(where[swapped.get(n, n)]) for n in lm.names}
    np.testing.assert_array_equal(plant(lm, PLANTINGS["right"]).indices, lm.indices)


class _Shift:
    """An analytic flow: z -> z + (0, 1, 2), so a permuted one is easy to check."""

    dim = 3

    def forward(self, z, ode):
        return z + np.arange(3.0)

    def inverse(self, x, ode):
        return x - np.arange(3.0)


def test_a_permuted_flow_carries_the_gaussian_to_the_permuted_embedding():
    perm = np.array([2, 0, 1])
    flow = PermutedFlow(_Shift(), perm)
    z = np.random.default_rng(0).normal(size=(5, 3))
    # P F(P^T z): the shift lands on the channels as permuted.
    np.testing.assert_allclose(flow.forward(z, ODEConfig()), z + np.arange(3.0)[perm])
    np.testing.assert_allclose(flow.inverse(flow.forward(z, ODEConfig()), ODEConfig()), z)


def test_unknown_plantings_and_shapes_are_refused(capsule_dataset):
    with pytest.raises(ConfigError, match="plantings"):
        VerdictBenchOptions(plantings=("sideways",))
    with pytest.raises(ConfigError, match="no shapes named"):
        run_verdict_benchmark(load_dataset(capsule_dataset), opts=VerdictBenchOptions(names=("capsule_9",)))


def test_every_pair_representation_and_planting_gets_a_verdict_and_its_true_error(capsule_dataset, tiny_fuse_config, tmp_path):
    config = dataclasses.replace(tiny_fuse_config, train=dataclasses.replace(tiny_fuse_config.train, steps=150))
    opts = VerdictBenchOptions(names=("capsule_0", "capsule_1"), representations=("mesh", "pcd"), plantings=("right", "mirror"), cloud_points=1500)
    result = run_verdict_benchmark(load_dataset(capsule_dataset), config, opts, show_progress=False)
    rows = result["rows"]
    assert [(r["representation"], r["planting"]) for r in rows] == [("mesh", "right"), ("mesh", "mirror"), ("pcd", "right"), ("pcd", "mirror")]
    for r in rows:
        assert r["status"] in ("ok", "failed") and {"flipped_share", "residual", "coverage", "error"} <= set(r)
    right = {r["representation"]: r for r in rows if r["planting"] == "right"}
    wrong = {r["representation"]: r for r in rows if r["planting"] == "mirror"}
    # The truth knows the planted map is wrong: the mirrored labelling sends the capsule's sides across.
    assert all(wrong[k]["error"] > 3 * right[k]["error"] for k in right)
    s = result["summary"]
    assert s["maps"] == 4 and set(s["by_representation"]) == {"mesh", "pcd"} and set(s["by_planting"]) == {"mirror"}
    assert s["right"] + s["bad"] == 2 and 0 <= s["wrong_caught_share"] <= 1
    bad = [r for r in rows if r["planting"] == "right" and r["error"] > opts.right_error]
    assert len(s["wrong_passed"]) == sum(r["status"] == "ok" for r in [*wrong.values(), *bad])
    json.dumps(result)
    assert "planted wrong maps caught" in format_verdict_table(result)


def test_the_command_prints_the_shares_and_writes_the_json(capsule_dataset, tmp_path, capsys):
    from fusereg.cli import main

    sets = ["train.steps=100", "train.batch_size=256", "train.pool_size=5000", "arch.width=32", "arch.depth=2", "refine.method=none"]
    out = tmp_path / "verdict.json"
    argv = ["bench", "verdict", "--dataset", str(capsule_dataset), "--shapes", "capsule_0,capsule_1", "--representations", "mesh"]
    argv += ["--plantings", "right,feet", "--out", str(out), "--no-cache", "-q", *(a for s in sets for a in ("--set", s))]
    assert main(argv) == 0
    assert "right maps passing" in capsys.readouterr().out
    assert json.loads(out.read_text())["summary"]["maps"] == 2
