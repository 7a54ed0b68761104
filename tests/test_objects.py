import numpy as np
import pytest
import trimesh

from e2e_segpose.objects import ObjectModel, bbox_corners, mesh_diameter


def test_bbox_corner_order_is_documented_bit_order():
    v = np.array([[-1.0, -2.0, -3.0], [1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    c = bbox_corners(v)
    assert c.shape == (8, 3)
    np.testing.assert_array_equal(c[0], [-1, -2, -3])
    np.testing.assert_array_equal(c[1], [-1, -2, 3])
    np.testing.assert_array_equal(c[2], [-1, 2, -3])
    np.testing.assert_array_equal(c[4], [1, -2, -3])
    np.testing.assert_array_equal(c[7], [1, 2, 3])


def test_diameter_of_a_box_is_its_space_diagonal():
    box = trimesh.creation.box((0.1, 0.2, 0.3))
    assert mesh_diameter(box.vertices) == pytest.approx(np.sqrt(0.01 + 0.04 + 0.09))


def test_surface_points_are_deterministic_and_on_the_surface():
    box = trimesh.creation.box((0.1, 0.2, 0.3))
    a = ObjectModel.from_mesh(box, 1, num_points=500)
    b = ObjectModel.from_mesh(box, 1, num_points=500)
    np.testing.assert_array_equal(a.points, b.points)
    # every sampled point lies on one of the faces: one coordinate at +-half extent
    half = np.array([0.05, 0.1, 0.15])
    on_face = np.isclose(np.abs(a.points), half, atol=1e-9).any(axis=1)
    assert on_face.all()


def test_load_ply_in_millimetres(tmp_path):
    box = trimesh.creation.box((100.0, 200.0, 300.0))  # millimetres, as BOP
    path = tmp_path / "obj_000001.ply"
    box.export(path)
    model = ObjectModel.load(path, 1, symmetric=True)
    np.testing.assert_allclose(np.abs(model.keypoints).max(axis=0), [0.05, 0.1, 0.15])
    assert model.diameter == pytest.approx(np.sqrt(0.01 + 0.04 + 0.09))
    assert model.symmetric and model.name == "obj_000001"


def test_bad_mesh_files_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.ply"):
        ObjectModel.load(tmp_path / "missing.ply", 1)
    bad = tmp_path / "bad.ply"
    bad.write_text("this is not a ply file")
    with pytest.raises(ValueError, match="bad.ply"):
        ObjectModel.load(bad, 1)


def test_embedded_objects(objects):
    assert [o.obj_id for o in objects] == [1, 2, 3, 4, 5, 6]
    assert len({o.name for o in objects}) == 6
    assert sum(o.symmetric for o in objects) >= 2
    assert sum(not o.symmetric for o in objects) >= 3
    for o in objects:
        assert 0.05 <= o.diameter <= 0.26, o.name
        assert o.mesh.visual.kind == "vertex"
        colours = np.asarray(o.mesh.visual.vertex_colors)[:, :3]
        assert len(colours) == len(o.mesh.vertices)
    mean_colours = np.array([np.asarray(o.mesh.visual.vertex_colors)[:, :3].mean(0) for o in objects])
    gaps = np.linalg.norm(mean_colours[:, None] - mean_colours[None], axis=-1) + np.eye(6) * 1e9
    assert gaps.min() > 20  # objects are told apart by colour
