"""fusereg.landmarks.format: the JSON format (indices, positions, per-shape tables) and its validation."""

import json

import numpy as np
import pytest

from fusereg.errors import ConfigError, FuseregError, LandmarkError
from fusereg.landmarks.format import HUMAN_LANDMARKS, Landmarks, load_landmarks, parse_landmarks

POINTS = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], dtype=float)


def test_indices_in_the_given_order():
    lm = parse_landmarks({"landmarks": {"a": 3, "b": 0, "c": 4}, "order": ["c", "a", "b"]}, POINTS)
    assert lm.names == ("c", "a", "b")
    np.testing.assert_array_equal(lm.indices, [4, 3, 0])
    assert lm.indices.dtype == np.int64


def test_default_order_is_the_key_order():
    lm = parse_landmarks({"landmarks": {"z": 1, "a": 2}})
    assert lm.names == ("z", "a")
    np.testing.assert_array_equal(lm.indices, [1, 2])


def test_positions_snap_to_the_nearest_point():
    table = {"landmarks": {"near_x": [0.9, 0.1, -0.05], "near_top": [0.8, 1.2, 0.9], "index": 2}}
    # 9 % and 17 % of the diagonal away: beyond the default max_snap, so it is relaxed here.
    lm = parse_landmarks(table, POINTS, max_snap=0.2)
    np.testing.assert_array_equal(lm.indices, [1, 4, 2])


def test_positions_need_points():
    with pytest.raises(LandmarkError, match="'tip'.*position"):
        parse_landmarks({"landmarks": {"tip": [0.0, 0.0, 1.0]}})


def test_order_naming_a_missing_landmark():
    with pytest.raises(LandmarkError, match=r"\['b'\]"):
        parse_landmarks({"landmarks": {"a": 0}, "order": ["a", "b"]}, POINTS)


@pytest.mark.parametrize("value", ["3", True, [0.0, 1.0], 2.5, None, [1, 2, "x"]])
def test_bad_values_name_the_landmark(value):
    with pytest.raises(LandmarkError, match="'nose'"):
        parse_landmarks({"landmarks": {"nose": value}}, POINTS)


def test_table_without_landmarks():
    with pytest.raises(LandmarkError, match="'landmarks'"):
        parse_landmarks({"order": ["a"]}, POINTS)
    with pytest.raises(LandmarkError, match="'landmarks'"):
        parse_landmarks({"landmarks": [1, 2]}, POINTS)


def test_out_of_range_index_is_reported_with_its_name():
    with pytest.raises(LandmarkError, match=r"out of range \[0, 5\).*'b', 5") as exc:
        parse_landmarks({"landmarks": {"a": 0, "b": 5}}, POINTS, what="shape.json")
    assert "shape.json" in str(exc.value)
    with pytest.raises(LandmarkError, match="out of range"):
        parse_landmarks({"landmarks": {"a": -1}}, POINTS)


def test_two_landmarks_on_one_point():
    with pytest.raises(LandmarkError, match="same point"):
        parse_landmarks({"landmarks": {"a": 1, "b": [0.95, 0.0, 0.0]}}, POINTS)


def test_a_position_far_off_the_surface_is_refused(tmp_path):
    # 9 units from a shape 1.7 across; two such positions once snapped to one point, and the
    # message said so ("same point") instead of what was wrong.
    path = tmp_path / "far.json"
    path.write_text(json.dumps({"landmarks": {"a": 0, "head_top": [10.0, 0.0, 0.0], "b": [20.0, 0.0, 0.0]}}))
    with pytest.raises(LandmarkError, match=r"landmark 'head_top' is 9 from the nearest point.*5% of the shape's size.*max_snap") as exc:
        load_landmarks(path, POINTS)
    assert str(path) in str(exc.value) and "same point" not in str(exc.value)


def test_max_snap_is_a_share_of_the_diagonal_and_can_be_relaxed():
    table = {"landmarks": {"a": [1.5, 0.0, 0.0]}}  # 0.5 from (1, 0, 0): 29 % of the diagonal
    with pytest.raises(LandmarkError, match="'a' is 0.5 from"):
        parse_landmarks(table, POINTS)
    np.testing.assert_array_equal(parse_landmarks(table, POINTS, max_snap=0.3).indices, [1])
    np.testing.assert_array_equal(parse_landmarks(table, POINTS, max_snap=None).indices, [1])
    with pytest.raises(ConfigError, match="max_snap"):
        parse_landmarks(table, POINTS, max_snap=-1)


def test_duplicate_landmark_names_in_a_file_are_refused(tmp_path):
    path = tmp_path / "dup.json"
    path.write_text('{"landmarks": {"head_top": 0, "b": 1, "head_top": 2}}')
    with pytest.raises(FuseregError, match="duplicate key 'head_top'") as exc:
        load_landmarks(path, POINTS)
    assert str(path) in str(exc.value)


def test_a_missing_landmark_names_the_file(tmp_path):
    path = tmp_path / "two.json"
    path.write_text(json.dumps({"landmarks": {"head_top": 0, "right_hand": 1}}))
    lm = load_landmarks(path, POINTS)
    with pytest.raises(LandmarkError, match=r"missing landmarks \['left_foot'\]") as exc:
        lm.reorder(["head_top", "left_foot"])
    assert str(path) in str(exc.value)
    # The file is remembered through reordering, and is no part of equality or the JSON.
    assert lm.reorder(["right_hand"]).source == str(path)
    assert "source" not in lm.to_json()


def test_landmarks_validation():
    with pytest.raises(LandmarkError, match="2 names but 3 indices"):
        Landmarks(("a", "b"), [0, 1, 2])
    with pytest.raises(LandmarkError, match="duplicate"):
        Landmarks(("a", "a"), [0, 1])
    lm = Landmarks(["a", "b"], [[0], [1]])
    assert lm.names == ("a", "b") and lm.indices.shape == (2,)
    assert lm.check(2) is lm
    with pytest.raises(LandmarkError, match="mesh_7"):
        lm.check(1, "mesh_7")


def test_reorder():
    lm = Landmarks(("a", "b", "c"), [10, 20, 30])
    r = lm.reorder(["c", "a"])
    assert r.names == ("c", "a")
    np.testing.assert_array_equal(r.indices, [30, 10])
    with pytest.raises(LandmarkError, match=r"missing landmarks \['d'\]"):
        lm.reorder(["a", "d"])


def test_json_round_trip():
    lm = Landmarks(("b", "a"), [7, 3])
    back = parse_landmarks(json.loads(json.dumps(lm.to_json())))
    assert back.names == lm.names
    np.testing.assert_array_equal(back.indices, lm.indices)


# --- files -------------------------------------------------------------------------------------


def test_load_a_file(tmp_path):
    path = tmp_path / "lm.json"
    path.write_text(json.dumps({"landmarks": {"a": 0, "b": [1, 1, 1]}}))
    lm = load_landmarks(path, POINTS)
    np.testing.assert_array_equal(lm.indices, [0, 4])


def test_per_shape_tables(tmp_path):
    path = tmp_path / "lm.json"
    path.write_text(json.dumps({"shapes": {"s1": {"landmarks": {"a": 0, "b": 1}}, "s2": {"landmarks": {"a": 3, "b": 2}}}}))
    np.testing.assert_array_equal(load_landmarks(path, POINTS, shape_name="s2").indices, [3, 2])
    np.testing.assert_array_equal(load_landmarks(path, POINTS, shape_name="s1").indices, [0, 1])
    with pytest.raises(LandmarkError, match=r"'s3'.*\['s1', 's2'\]") as exc:
        load_landmarks(path, POINTS, shape_name="s3")
    assert str(path) in str(exc.value)


def test_file_errors_name_the_file(tmp_path):
    missing = tmp_path / "none.json"
    with pytest.raises(FileNotFoundError, match="none.json"):
        load_landmarks(missing)
    bad = tmp_path / "bad.json"
    bad.write_text("{landmarks: ")
    with pytest.raises(FuseregError, match="not valid JSON") as exc:
        load_landmarks(bad)
    assert str(bad) in str(exc.value)
    listing = tmp_path / "list.json"
    listing.write_text("[1, 2, 3]")
    with pytest.raises(LandmarkError, match="JSON object"):
        load_landmarks(listing)
    out_of_range = tmp_path / "far.json"
    out_of_range.write_text(json.dumps({"landmarks": {"a": 99}}))
    with pytest.raises(LandmarkError, match="far.json"):
        load_landmarks(out_of_range, POINTS)


def test_faust_landmarks(faust_dir):
    from fusereg.shapes import load_shape

    mesh = load_shape(faust_dir / "tr_reg_000.off")
    lm = load_landmarks(faust_dir / "landmarks.json", mesh.points)
    assert lm.names == HUMAN_LANDMARKS
    np.testing.assert_array_equal(lm.indices, [412, 5891, 6593, 3323, 2119])
    # y is up in FAUST: the head is the highest landmark, the feet the lowest.
    y = mesh.points[lm.indices, 1]
    assert y[0] == y.max()
    assert set(np.argsort(y)[:2]) == {2, 3}


@pytest.mark.parametrize("value", ["[NaN, 0, 0]", "[0, Infinity, 0]", "[0, 0, 1e999]"])
def test_a_position_with_a_non_finite_coordinate_is_refused(tmp_path, value):
    # Python's json reads NaN, Infinity and an overflowing 1e999; KD-tree queries then raised.
    path = tmp_path / "lm.json"
    path.write_text('{"landmarks": {"tip": %s, "base": 0}}' % value)
    with pytest.raises(LandmarkError) as exc:
        load_landmarks(path, POINTS)
    assert str(exc.value).startswith(f"{path}: landmark 'tip' is not a position of three finite numbers: [")


def test_a_binary_file_is_not_json_text(tmp_path):
    path = tmp_path / "lm.json"
    path.write_bytes(bytes(range(256)))
    with pytest.raises(FuseregError) as exc:
        load_landmarks(path, POINTS)
    assert str(exc.value) == f"{path}: not a JSON text file (it does not read as UTF-8 text); give a JSON file"
