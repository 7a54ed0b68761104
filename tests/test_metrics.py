import csv
import math

import numpy as np
import pytest
import trimesh

from e2e_segpose.geometry import intrinsics_matrix, random_rotation
from e2e_segpose.metrics import (
    InstanceResult,
    add,
    adds,
    evaluate_instance,
    is_correct,
    median_depth_ratio,
    rep,
    results_table,
    write_table_csv,
    write_table_markdown,
)
from e2e_segpose.objects import ObjectModel

K = intrinsics_matrix(500.0, 520.0, 320.0, 240.0)
I3 = np.eye(3)


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ring(n: int = 12, radius: float = 0.05) -> np.ndarray:
    """Points on a circle about z with n-fold symmetry, plus a point on the axis."""
    a = np.arange(n) * 2 * np.pi / n
    return np.concatenate([np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros(n)], 1), [[0, 0, 0.02]]])


def test_pure_translation_offset_gives_add_equal_to_its_norm(rng):
    points = rng.uniform(-0.05, 0.05, (100, 3))
    R = random_rotation(rng)
    t = np.array([0.01, -0.02, 0.8])
    d = np.array([0.003, 0.004, -0.012])
    assert add(R, t + d, R, t, points) == pytest.approx(np.linalg.norm(d))
    assert adds(R, t + d, R, t, points) <= add(R, t + d, R, t, points) + 1e-12
    assert add(R, t, R, t, points) == 0.0 and adds(R, t, R, t, points) == 0.0


def test_adds_by_hand():
    # GT points at x = 0 and 0.1; the estimate moves them to 0.1 and 0.2 -> nearest: 0.1 and 0
    points = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    t = np.array([0.0, 0.0, 1.0])
    assert adds(I3, t + [0.1, 0, 0], I3, t, points) == pytest.approx(0.05)
    assert add(I3, t + [0.1, 0, 0], I3, t, points) == pytest.approx(0.1)


def test_nearest_neighbour_directions():
    # a non-rigid "estimate" (x scaled by 2) makes the two matching directions differ:
    # GT x = {0, 0.1, 0.3}, estimate x = {0, 0.2, 0.6}
    points = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.3, 0.0, 0.0]])
    t = np.array([0.0, 0.0, 1.0])
    stretch = np.diag([2.0, 1.0, 1.0])
    # ADD-S: each GT point to its nearest estimated point -> 0, 0.1, 0.1
    assert adds(stretch, t, I3, t, points) == pytest.approx(0.2 / 3)
    # symmetric REP: each estimated projection (u = 0, 100, 300) to its nearest GT one (0, 50, 150)
    K1 = intrinsics_matrix(500.0, 500.0, 0.0, 0.0)
    assert rep(stretch, t, I3, t, K1, points, symmetric=True) == pytest.approx(200 / 3)


def test_rotation_by_a_symmetry_gives_zero_adds_but_positive_add(rng):
    points = _ring(12, 0.05)
    R_gt = random_rotation(rng)
    R_est = R_gt @ _rot_z(2 * np.pi / 12 * 3)  # a symmetry of the ring (quarter turn)
    t = np.array([0.02, 0.01, 0.7])
    assert adds(R_est, t, R_gt, t, points) == pytest.approx(0.0, abs=1e-12)
    # ring points move by the chord of a quarter turn, the axis point does not move
    assert add(R_est, t, R_gt, t, points) == pytest.approx(12 / 13 * 0.05 * np.sqrt(2))
    assert rep(R_est, t, R_gt, t, K, points, symmetric=True) == pytest.approx(0.0, abs=1e-9)
    assert rep(R_est, t, R_gt, t, K, points) > 1.0


def test_rep_of_a_translation_along_the_optical_axis_by_hand():
    points = np.array([[0.1, 0.0, 0.0], [0.0, 0.2, 0.0]])
    # GT at depth 1, estimate at depth 2: u = fx X / Z + cx, so the offsets are fx*0.1/2 and fy*0.2/2
    value = rep(I3, np.array([0.0, 0.0, 2.0]), I3, np.array([0.0, 0.0, 1.0]), K, points)
    assert value == pytest.approx((500 * 0.05 + 520 * 0.1) / 2)


def test_symmetric_rep_is_never_larger(rng):
    points = rng.uniform(-0.05, 0.05, (200, 3))
    for _ in range(5):
        R_gt, R_est = random_rotation(rng), random_rotation(rng)
        t_gt = np.array([0.0, 0.0, 0.8]) + rng.uniform(-0.05, 0.05, 3)
        t_est = t_gt + rng.uniform(-0.02, 0.02, 3)
        assert rep(R_est, t_est, R_gt, t_gt, K, points, symmetric=True) <= rep(R_est, t_est, R_gt, t_gt, K, points)
        assert adds(R_est, t_est, R_gt, t_gt, points) <= add(R_est, t_est, R_gt, t_gt, points)


def test_symmetric_rep_by_hand():
    # estimated projections at u = 0 and 10 px from the GT ones at 0 and 4: nearest distances 0 and 6
    points = np.array([[0.0, 0.0, 0.0], [0.008, 0.0, 0.0]])  # 500 * 0.008 / 1 = 4 px apart
    K1 = intrinsics_matrix(500.0, 500.0, 0.0, 0.0)
    t = np.array([0.0, 0.0, 1.0])
    # scaling the x axis by 2.5 puts the second estimated point at 10 px
    R_est = np.diag([2.5, 1.0, 1.0])
    assert rep(R_est, t, I3, t, K1, points, symmetric=True) == pytest.approx(3.0)
    assert rep(R_est, t, I3, t, K1, points) == pytest.approx(3.0)
    # swapping the points (a symmetry of the pair) is free only for the symmetric version
    R_flip = _rot_z(np.pi)
    t_flip = t + [0.008, 0.0, 0.0]
    assert rep(R_flip, t_flip, I3, t, K1, points, symmetric=True) == pytest.approx(0.0, abs=1e-9)
    assert rep(R_flip, t_flip, I3, t, K1, points) == pytest.approx(4.0)


def test_zero_depth_gives_inf_not_nan():
    points = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    assert rep(I3, np.array([0.0, 0.0, 0.0]), I3, np.array([0.0, 0.0, 1.0]), K, points) == math.inf


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"R_est": np.eye(4)}, "R_est"),
        ({"t_gt": np.zeros(4)}, "t_gt"),
        ({"points": np.zeros((5, 2))}, "points"),
        ({"points": np.zeros((0, 3))}, "points"),
        ({"K": np.eye(2)}, "K"),
        ({"t_est": np.array([0.0, np.nan, 1.0])}, "t_est"),
    ],
)
def test_shape_validation_names_the_argument(kwargs, name):
    t = np.array([0, 0, 1.0])
    args = {"R_est": I3, "t_est": t, "R_gt": I3, "t_gt": t, "K": K, "points": np.ones((3, 3))}
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        rep(**args)
    if name != "K":
        del args["K"]
        with pytest.raises(ValueError, match=name):
            add(**args)


def test_translation_column_vector_is_accepted():
    points = np.ones((4, 3))
    assert add(I3, np.array([[0.0], [0.0], [1.1]]), I3, np.array([0.0, 0.0, 1.0]), points) == pytest.approx(0.1)


def test_thresholds_and_accuracy():
    assert is_correct(4.9, 5.0) and not is_correct(5.0, 5.0) and not is_correct(None, 5.0)
    assert not is_correct(math.inf, 5.0)
    # REP-5px and ADD-0.1d (0.1 * diameter = 0.02 m here); a missed detection fails both
    assert InstanceResult(1, 4.9, 0.019, 0.2).rep_correct and InstanceResult(1, 4.9, 0.019, 0.2).add_correct
    assert not InstanceResult(1, 5.0, 0.021, 0.2).rep_correct and not InstanceResult(1, 5.0, 0.021, 0.2).add_correct
    missed = InstanceResult(1, None, None, 0.2)
    assert not missed.detected and not missed.rep_correct and not missed.add_correct


def test_evaluate_instance_uses_symmetric_variants():
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    sym = ObjectModel.from_mesh(box, 1, symmetric=True, num_points=300)
    asym = ObjectModel.from_mesh(box, 2, symmetric=False, num_points=300)
    t = np.array([0.0, 0.0, 0.6])
    R_est = _rot_z(np.pi / 2)  # a symmetry of the cube
    r_sym = evaluate_instance(sym, I3, t, K, R_est, t)
    r_asym = evaluate_instance(asym, I3, t, K, R_est, t)
    assert r_sym.symmetric and r_sym.diameter == sym.diameter
    assert r_sym.add_m == pytest.approx(adds(R_est, t, I3, t, sym.points))
    assert r_sym.rep_px == pytest.approx(rep(R_est, t, I3, t, K, sym.points, symmetric=True))
    assert r_asym.add_m == pytest.approx(add(R_est, t, I3, t, asym.points))
    assert r_sym.add_m < 0.1 * sym.diameter < r_asym.add_m
    assert r_sym.add_correct and not r_asym.add_correct
    assert r_sym.depth_ratio == pytest.approx(1.0)
    farther = evaluate_instance(asym, I3, t, K, I3, t * 1.25)
    assert farther.depth_ratio == pytest.approx(1.25)
    missed = evaluate_instance(sym, I3, t, K)
    assert missed.rep_px is None and missed.add_m is None and not missed.detected and missed.depth_ratio is None
    assert median_depth_ratio([r_sym, farther, farther, missed]) == pytest.approx(1.25)
    assert median_depth_ratio([missed]) is None
    assert not missed.rep_correct and not missed.add_correct
    with pytest.raises(ValueError, match="R_est and t_est"):
        evaluate_instance(sym, I3, t, K, R_est=I3)


def _records():
    # obj 5 (d = 0.2 m): 4 instances; REP ok for 3 (last one missed), ADD ok for 2 (< 0.02 m)
    # obj 2 (d = 0.1 m, symmetric): 2 instances; REP ok 1, ADD ok 2 (< 0.01 m)
    return [
        InstanceResult(5, 1.0, 0.010, 0.2),
        InstanceResult(5, 4.9, 0.030, 0.2),
        InstanceResult(5, 2.0, 0.019, 0.2),
        InstanceResult(5, None, None, 0.2),
        InstanceResult(2, 7.0, 0.009, 0.1, symmetric=True),
        InstanceResult(2, 3.0, 0.001, 0.1, symmetric=True),
    ]


def test_results_table_by_hand():
    table = results_table(_records(), names={5: "can", 2: "bowl"})
    bowl, can = table.rows  # sorted by obj_id
    assert (bowl.label, bowl.obj_id, bowl.symmetric, bowl.instances, bowl.detected) == ("bowl", 2, True, 2, 2)
    assert bowl.rep_5px == pytest.approx(50.0) and bowl.add_01d == pytest.approx(100.0)
    assert (can.label, can.instances, can.detected) == ("can", 4, 3)
    assert can.rep_5px == pytest.approx(75.0) and can.add_01d == pytest.approx(50.0)
    # Average: mean over objects (not over the 6 instances, which would give 66.7 for ADD)
    assert table.average.label == "Average" and table.average.instances == 6 and table.average.detected == 5
    assert table.average.rep_5px == pytest.approx(62.5) and table.average.add_01d == pytest.approx(75.0)
    assert results_table(_records()).rows[0].label == "obj_2"


def test_table_writers(tmp_path):
    table = results_table(_records(), names={5: "can", 2: "bowl"})
    path = write_table_csv(table, tmp_path / "out" / "results.csv")
    with path.open() as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["object", "obj_id", "symmetric", "instances", "detected", "REP-5px", "ADD-0.1d"]
    assert rows[1] == ["bowl", "2", "True", "2", "2", "50.0000", "100.0000"]
    assert rows[2] == ["can", "5", "False", "4", "3", "75.0000", "50.0000"]
    assert rows[3] == ["Average", "", "False", "6", "5", "62.5000", "75.0000"]
    md = write_table_markdown(table, tmp_path / "results.md").read_text().splitlines()
    assert md[0].startswith("| Object |") and "REP-5px" in md[0] and "ADD-0.1d" in md[0]
    assert md[2] == "| bowl* | 2 | 2 | 2 | 50.0 | 100.0 |"
    assert md[3] == "| can | 5 | 4 | 3 | 75.0 | 50.0 |"
    assert md[4] == "| Average |  | 6 | 5 | 62.5 | 75.0 |"


def test_table_validation():
    with pytest.raises(ValueError, match="results"):
        results_table([])
    with pytest.raises(ValueError, match="symmetric"):
        results_table([InstanceResult(1, 1.0, 0.1, 1.0, True), InstanceResult(1, 1.0, 0.1, 1.0, False)])
    with pytest.raises(ValueError, match="diameter"):
        InstanceResult(1, 1.0, 0.1, 0.0)
    with pytest.raises(ValueError, match="rep_px"):
        InstanceResult(1, float("nan"), 0.1, 1.0)


def test_paired_comparison_counts_discordant_instances_and_mcnemar_p():
    from e2e_segpose.metrics import paired_comparison

    def results(add_m: list[float | None]) -> list[InstanceResult]:
        return [InstanceResult(1, 1.0, a, 1.0) for a in add_m]  # ADD-0.1d threshold 0.1 m

    first = results([0.05, 0.05, 0.2, 0.2, 0.2, None, 0.05])
    second = results([0.05, 0.2, 0.05, 0.05, 0.05, 0.05, 0.05])
    paired = paired_comparison(first, second)
    assert (paired.gained, paired.lost) == (4, 1)
    assert paired.p_value == pytest.approx(2 * (1 + 5) / 32)  # 2 P[Bin(5, 1/2) <= 1] = 0.375
    assert paired_comparison(first, first).p_value == 1.0
    many = paired_comparison(results([0.2] * 20), results([0.05] * 20))
    assert (many.gained, many.lost) == (20, 0) and many.p_value == pytest.approx(2 / 2**20)
    assert (paired.p_shown, many.p_shown) == (0.38, 1.9e-06)  # two significant digits, never 0
    rep = paired_comparison([InstanceResult(1, 6.0, 0.0, 1.0)], [InstanceResult(1, 4.0, 0.0, 1.0)], "REP-5px")
    assert (rep.gained, rep.lost) == (1, 0)
    with pytest.raises(ValueError, match="same instances"):
        paired_comparison(first, second[:-1])
    with pytest.raises(ValueError, match="criterion"):
        paired_comparison(first, second, "ADD")
