"""fusereg.landmarks.detection: extremities of synthetic limbs, and landmarks of virtual FAUST scans.

The FAUST tests scan registrations with the virtual body scanner and clean them as a real scan
would be; the truth is the scanned registration's own landmark vertices (the same index on
every FAUST file).
"""

import json

import numpy as np
import pytest
import trimesh

from fusereg.embedding import EmbeddingSpec
from fusereg.errors import ConfigError, LandmarkError
from fusereg.geodesics import HeatGeodesicSolver
from fusereg.landmarks.detection import (
    DetectorConfig,
    LandmarkDetection,
    TemplateLandmarks,
    detect_landmarks,
    find_extremities,
    template_landmarks,
)
from fusereg.landmarks.format import HUMAN_LANDMARKS, load_landmarks
from fusereg.scan.cleanup import CleanupConfig, clean_point_cloud
from fusereg.scan.scanner import scan_mesh
from fusereg.shapes import PointCloud, load_shape

SIDES = {"right_hand": "left_hand", "left_hand": "right_hand", "right_foot": "left_foot", "left_foot": "right_foot"}


# --- synthetic limbs ---------------------------------------------------------------------------


def _limbs(directions, lengths, radius: float = 0.12, density: float = 4000.0, seed: int = 0) -> tuple[PointCloud, np.ndarray]:
    """A cloud sampled on the union of capsules that start at the origin, one per direction.

    Returns the cloud and (K, 3) the limbs' tips (end of each axis plus the radius).
    """
    rng = np.random.default_rng(seed)
    dirs = np.asarray(directions, dtype=np.float64)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    samples = []
    for d, length in zip(dirs, lengths):
        cap = trimesh.creation.capsule(height=length, radius=radius, count=[16, 16])
        cap.apply_translation([0.0, 0.0, length / 2])  # one cap's centre at the origin
        cap.apply_transform(trimesh.geometry.align_vectors([0.0, 0.0, 1.0], d))
        samples.append(trimesh.sample.sample_surface(cap, int(density * cap.area), seed=int(rng.integers(2**31)))[0])

    def inside(p, d, length):
        t = np.clip(p @ d, 0.0, length)
        return np.linalg.norm(p - t[:, None] * d, axis=1) < radius - 1e-9

    kept = []
    for i, p in enumerate(samples):
        outside = np.ones(len(p), dtype=bool)
        for j, (d, length) in enumerate(zip(dirs, lengths)):
            if j != i:
                outside &= ~inside(p, d, length)
        kept.append(p[outside])
    tips = dirs * (np.asarray(lengths)[:, None] + radius)
    return PointCloud(np.vstack(kept), name="limbs"), tips


# Five limbs roughly in a plane, of different lengths, like a body seen from the front.
STAR_DIRECTIONS = [[np.cos(a), np.sin(a), 0.2 * np.sin(3 * a)] for a in np.radians([90, 162, 234, 306, 18])]
STAR_LENGTHS = [1.0, 0.9, 1.2, 1.1, 0.8]


@pytest.fixture(scope="module")
def star():
    cloud, tips = _limbs(STAR_DIRECTIONS, STAR_LENGTHS)
    return cloud, tips, HeatGeodesicSolver(cloud)


def test_find_extremities_finds_the_five_tips_of_a_star(star):
    cloud, tips, solver = star
    ext = find_extremities(cloud.points, solver)
    k = len(ext.indices)
    assert 5 <= k <= DetectorConfig().candidates
    assert ext.center_distance.shape == (k,) and ext.distances.shape == (len(cloud.points), k)
    found = cloud.points[ext.indices[:5]]
    gap = np.linalg.norm(found[:, None] - tips[None], axis=2)  # (found, tip)
    nearest = np.argmin(gap, axis=1)
    assert sorted(nearest.tolist()) == [0, 1, 2, 3, 4]  # one per tip
    assert gap.min(axis=1).max() < 0.1  # radius 0.12, arms about 1
    # The centre lies on the hub; the five come farthest first; the columns are their distances.
    assert np.linalg.norm(cloud.points[ext.center]) < 0.2
    assert (np.diff(ext.center_distance[:5]) <= 0).all()
    np.testing.assert_allclose(ext.distances[ext.center], ext.center_distance, rtol=0.05)
    np.testing.assert_allclose(ext.distances[ext.indices, np.arange(k)], 0.0, atol=1e-9)
    # Limb ends stand far above their saddles at the hub; anything else is noise.
    assert ext.persistence[:5].min() > 0.5 and 0 <= ext.ambiguity < 0.2


def test_star_extremities_do_not_depend_on_point_order(star):
    cloud, tips, _ = star
    perm = np.random.default_rng(0).permutation(len(cloud.points))
    shuffled = PointCloud(cloud.points[perm], name="shuffled")
    ext = find_extremities(shuffled.points, HeatGeodesicSolver(shuffled))
    found = shuffled.points[ext.indices[:5]]
    assert sorted(np.argmin(np.linalg.norm(found[:, None] - tips[None], axis=2), axis=1).tolist()) == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("seed", range(3))
def test_a_shape_with_three_limbs_is_refused_with_how_to_pass_landmarks(seed):
    # Noise makes local maxima along the back of each limb; none of them is a limb end.
    cloud, _ = _limbs(STAR_DIRECTIONS[:3], STAR_LENGTHS[:3], seed=seed)
    solver = HeatGeodesicSolver(cloud)
    with pytest.raises(LandmarkError, match="a body has 5") as info:
        detect_landmarks(cloud, solver)
    message = str(info.value)
    assert "fusereg landmarks pick" in message
    assert '"landmarks"' in message and "head_top" in message  # the JSON form too
    with pytest.raises(LandmarkError, match="fusereg landmarks pick"):
        find_extremities(cloud.points, solver, DetectorConfig(min_extremities=5))


# --- settings ----------------------------------------------------------------------------------


def test_detector_config_defaults_are_valid():
    config = DetectorConfig()
    assert 5 <= config.candidates <= 10 and 0 < config.suppression < 1 and config.class_tolerance > 0 and config.side_tolerance > 0


@pytest.mark.parametrize(
    "changes, match",
    [
        ({"suppression": 0.0}, "suppression"),
        ({"suppression": 1.0}, "suppression"),
        ({"neighbors": 0}, "neighbors >= 1"),
        ({"candidates": 4}, "5 <= candidates <= 10"),
        ({"candidates": 11}, "5 <= candidates <= 10"),
        ({"min_persistence": 1.0}, "min_persistence"),
        ({"classes": 0}, "classes >= 1"),
        ({"samples": 5}, "samples >= 10"),
        ({"class_tolerance": 0.0}, "class_tolerance"),
        ({"side_tolerance": -1.0}, "side_tolerance"),
    ],
)
def test_detector_config_validation(changes, match):
    with pytest.raises(ConfigError, match=match):
        DetectorConfig(**changes)


# --- FAUST -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def template(faust_dir):
    """tr_reg_000 as the template: (mesh, landmarks, TemplateLandmarks)."""
    mesh = load_shape(faust_dir / "tr_reg_000.off", kind="mesh")
    lm = load_landmarks(faust_dir / "landmarks.json", mesh.points)
    return mesh, lm, template_landmarks(mesh, lm, EmbeddingSpec().solver(mesh))


@pytest.fixture(scope="module", params=["tr_reg_000", "tr_reg_040"])
def scan(request, faust_dir, template):
    """A cleaned virtual body-scanner scan: (cloud, its solver, {name: true position})."""
    name = request.param
    mesh = load_shape(faust_dir / f"{name}.off", kind="mesh")
    raw = scan_mesh(mesh, "body_scanner", seed=0).to_point_cloud(name)
    cloud, _ = clean_point_cloud(raw, CleanupConfig(target_points=20000))
    truth = dict(zip(template[1].names, mesh.vertices[template[1].indices]))
    return cloud, EmbeddingSpec().solver(cloud), truth


@pytest.fixture(scope="module")
def detection(scan, template) -> LandmarkDetection:
    cloud, solver, _ = scan
    return detect_landmarks(cloud, solver, template[2])


def test_four_extremities_are_labelled_with_the_missing_one_left_out(scan, template, monkeypatch):
    # A one-view scan hides a hand: the detector finds four extremities. The labelling names the
    # head and feet, leaves one hand out, and cannot tell which hand is left (no pair to
    # compare): the other side lies within the margins, for the fits to decide.
    from fusereg.landmarks import detection as ld

    cloud, solver, truth = scan
    ext = find_extremities(cloud.points, solver)
    tips = cloud.points[ext.indices[:5]]  # the five limb ends
    hidden = int(np.argmin(np.linalg.norm(tips - truth["left_hand"], axis=1)))
    keep = [i for i in range(5) if i != hidden]
    four = ld.Extremities(ext.indices[keep], ext.center, ext.center_distance[keep], ext.persistence[keep], ext.distances[:, keep])
    monkeypatch.setattr(ld, "find_extremities", lambda *a, **k: four)
    found = ld.detect_landmarks(cloud, solver, template[2])
    names = found.landmarks.names
    assert len(names) == 4 and names[0] == "head_top" and {"right_foot", "left_foot"} <= set(names)
    hand = next(n for n in names if n.endswith("hand"))
    position = dict(zip(names, cloud.points[found.landmarks.indices]))
    assert np.linalg.norm(position["head_top"] - truth["head_top"]) < 0.1
    assert min(np.linalg.norm(position[hand] - truth[n]) for n in ("right_hand", "left_hand")) < 0.1
    assert found.alternatives >= 1 and found.confidence < 1.0
    assert found.hypotheses[0].order.count(-1) == 1 and json.dumps(found.to_dict())
    with pytest.raises(LandmarkError, match="a template"):
        ld.detect_landmarks(cloud, solver)


def test_template_landmarks_fields(template):
    mesh, _, info = template
    assert isinstance(info, TemplateLandmarks)
    assert info.landmarks.names == HUMAN_LANDMARKS
    assert info.embedding.shape == (len(mesh.vertices), 5)
    # Each true landmark is nearest its own extremity (column), in HUMAN_LANDMARKS order.
    at_landmarks = info.embedding[info.landmarks.indices]
    np.testing.assert_array_equal(np.argmin(at_landmarks, axis=1), np.arange(5))


def test_the_template_detects_its_own_landmarks(template):
    mesh, lm, info = template
    found = detect_landmarks(mesh, EmbeddingSpec().solver(mesh), info)
    # Hands and feet refine onto the template's own landmarks; the head top stays its extremity.
    np.testing.assert_array_equal(found.landmarks.indices[1:], lm.reorder(HUMAN_LANDMARKS).indices[1:])
    assert found.landmarks.indices[0] == info.extremities.indices[0]
    np.testing.assert_array_equal(found.extremities.indices, info.extremities.indices)


def test_detected_hands_and_feet_are_on_the_right_side(scan, detection):
    cloud, _, truth = scan
    found = dict(zip(detection.landmarks.names, cloud.points[detection.landmarks.indices]))
    assert detection.landmarks.names == HUMAN_LANDMARKS
    for name, other in SIDES.items():
        own, opposite = (np.linalg.norm(found[name] - truth[n]) for n in (name, other))
        assert own < opposite, f"{cloud.name}: {name} is {own:.3f} m from its landmark, {opposite:.3f} m from {other}'s"
        assert own < 0.1, f"{cloud.name}: {name} is {own:.3f} m off"


def test_detected_head_is_near_the_head_top(scan, detection):
    cloud, _, truth = scan
    assert np.linalg.norm(cloud.points[detection.landmarks.indices[0]] - truth["head_top"]) < 0.15


def test_detection_confidence_and_directions(scan, detection):
    assert 0.0 <= detection.confidence <= 1.0
    assert set(detection.parts) == {"labelling", "sides", "front"}
    assert all(0.0 <= v <= 1.0 for v in detection.parts.values())
    # The confidence is the margin to the runner-up, whichever way it differs.
    assert detection.confidence == pytest.approx(min(detection.parts["labelling"], detection.parts["sides"]))
    costs = [h.cost for h in detection.hypotheses]
    assert costs == sorted(costs) and costs[0] == 0.0 and detection.chosen == 0
    # FAUST stands y-up and faces +z.
    np.testing.assert_allclose(np.linalg.norm(detection.up), 1.0)
    np.testing.assert_allclose(np.linalg.norm(detection.front), 1.0)
    assert detection.up @ [0.0, 1.0, 0.0] > 0.95
    assert detection.front @ [0.0, 0.0, 1.0] > 0.9
    assert abs(detection.up @ detection.front) < 0.1


def test_detection_to_dict_is_json(scan, detection):
    d = json.loads(json.dumps(detection.to_dict()))
    assert set(d) == {"landmarks", "extremities", "up", "front", "confidence", "parts", "chosen", "alternatives", "hypotheses", "candidates"}
    assert d["hypotheses"][0]["cost"] == 0.0 and len(d["hypotheses"][0]["order"]) == 5
    assert list(d["landmarks"]) == list(HUMAN_LANDMARKS)
    assert [d["landmarks"][n] for n in HUMAN_LANDMARKS] == detection.landmarks.indices.tolist()
    assert d["confidence"] == detection.confidence


def test_without_template_the_landmarks_are_the_extremities(scan, detection):
    cloud, solver, _ = scan
    plain = detect_landmarks(cloud, solver)
    np.testing.assert_array_equal(plain.landmarks.indices, plain.extremities.indices)
    np.testing.assert_array_equal(plain.extremities.indices, detection.extremities.indices)


def test_a_given_front_decides_left_from_right(scan, template):
    cloud, solver, _ = scan
    facing = detect_landmarks(cloud, solver, template[2], front=[0.0, 0.0, 1.0])
    backwards = detect_landmarks(cloud, solver, template[2], front=[0.0, 0.0, -1.0])
    assert facing.parts["front"] == backwards.parts["front"] == 1.0
    np.testing.assert_allclose(facing.front @ [0.0, 0.0, 1.0], 1.0, atol=0.01)
    raw = dict(zip(HUMAN_LANDMARKS, facing.extremities.indices))
    flipped = dict(zip(HUMAN_LANDMARKS, backwards.extremities.indices))
    assert flipped["head_top"] == raw["head_top"]
    for name, other in SIDES.items():
        assert flipped[name] == raw[other]


# --- hypotheses, sides and up on FAUST meshes --------------------------------------------------


def _sides_right(points: np.ndarray, found, truth: dict) -> bool:
    at = dict(zip(found.names, points[found.indices]))
    return all(np.linalg.norm(at[n] - truth[n]) < np.linalg.norm(at[n] - truth[o]) for n, o in SIDES.items())


@pytest.fixture(scope="module")
def faust_mesh(faust_dir, template):
    """tr_reg_040 as a mesh, its detection and its true landmark positions."""
    mesh = load_shape(faust_dir / "tr_reg_040.off", kind="mesh")
    truth = dict(zip(template[1].names, mesh.vertices[template[1].indices]))
    return mesh, detect_landmarks(mesh, EmbeddingSpec().solver(mesh), template[2]), truth


def test_a_mirrored_labelling_is_rejected_by_the_scorer(faust_mesh):
    mesh, found, truth = faust_mesh
    assert _sides_right(mesh.vertices, found.landmarks, truth)
    best = found.hypotheses[0]
    mirror = next(h for h in found.hypotheses if h.order == (best.order[0], best.order[4], best.order[3], best.order[2], best.order[1]))
    # The GFE cannot tell a symmetric body from its mirror; the body's directions can, by a margin.
    assert mirror.distance == pytest.approx(best.distance)
    assert best.hands > 0.5 and best.feet > 0.5 and mirror.hands < -0.5 and mirror.feet < -0.5
    assert mirror.cost > 1.0 and found.parts["sides"] == 1.0
    # Single swaps (only the hands, or only the feet) differ in the GFE itself.
    swaps = [h for h in found.hypotheses if h.order[0] == best.order[0] and set(h.order) == set(best.order) and h not in (best, mirror)]
    assert swaps and all(h.distance > 1.02 * best.distance and h.cost > 1.0 for h in swaps)


def test_asking_for_another_hypothesis_follows_it(faust_mesh, template):
    mesh, found, _ = faust_mesh
    second = detect_landmarks(mesh, EmbeddingSpec().solver(mesh), template[2], hypothesis=1)
    assert second.chosen == 1 and tuple(second.hypotheses[1].order) == found.hypotheses[1].order
    assert not np.array_equal(second.extremities.indices, found.extremities.indices)
    with pytest.raises(ConfigError, match="hypothesis 999"):
        detect_landmarks(mesh, EmbeddingSpec().solver(mesh), template[2], hypothesis=999)


@pytest.mark.parametrize(
    "turn, up",
    [
        ([0.0, 0.0, -np.pi / 2], [1.0, 0.0, 0.0]),  # lying along x (FAUST's y-up turned onto x)
        ([np.pi, 0.0, 0.0], [0.0, -1.0, 0.0]),  # upside down
        ([np.pi / 2, 0.0, 0.0], [0.0, 0.0, 1.0]),  # z up, as Anny and Blender stand
    ],
)
def test_up_and_sides_come_from_the_body_not_its_pose_in_space(faust_mesh, template, turn, up):
    from scipy.spatial.transform import Rotation

    mesh, _, truth = faust_mesh
    rot = Rotation.from_rotvec(turn)
    turned = type(mesh)(rot.apply(mesh.vertices), mesh.faces, name="turned")
    found = detect_landmarks(turned, EmbeddingSpec().solver(turned), template[2])
    assert found.up @ np.asarray(up) > 0.95
    assert found.front @ rot.apply([0.0, 0.0, 1.0]) > 0.9  # FAUST faces +z
    assert _sides_right(turned.vertices, found.landmarks, {k: rot.apply(v) for k, v in truth.items()})


def test_clasped_hands_on_a_scan_leave_the_labelling_in_doubt(faust_dir, template):
    """tr_reg_016 holds its hands together: on a scan the two hands touch and their geodesics
    mix, so the detector must not be sure, and the right labelling must be among its rivals."""
    mesh = load_shape(faust_dir / "tr_reg_016.off", kind="mesh")
    raw = scan_mesh(mesh, "body_scanner", seed=0).to_point_cloud("tr_reg_016")
    cloud, _ = clean_point_cloud(raw, CleanupConfig(target_points=20000))
    solver = EmbeddingSpec().solver(cloud)
    found = detect_landmarks(cloud, solver, template[2])
    truth = dict(zip(template[1].names, mesh.vertices[template[1].indices]))
    assert found.confidence < 1.0 and found.alternatives >= 1
    right = [k for k, h in enumerate(found.hypotheses[: found.alternatives + 1]) if _sides_right(cloud.points, detect_landmarks(cloud, solver, template[2], hypothesis=k).landmarks, truth)]
    assert right, "the right labelling is not among the hypotheses within the margins"
