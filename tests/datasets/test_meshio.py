"""Mesh file formats: the source OFF reader and the parts OBJ."""

import numpy as np
import pytest

from packbench.datasets.meshio import read_off


def test_read_off__comments_counts_on_the_keyword_line_and_colours():
    data = b"# made by hand\nCOFF 4 2 0 # counts here\n0 0 0 255 0 0\n1 0 0 255 0 0\n1 1 0 0 0 0\n0 1 0 0 0 0\n" \
           b"4 0 1 2 3 10 20 30\n3 0 2 1\n"
    v, f = read_off(data, "c.off")
    np.testing.assert_array_equal(v[:, 2], 0.0)
    assert f.tolist() == [[0, 1, 2], [0, 2, 3], [0, 2, 1]]  # the quad becomes a fan, colours ignored


def test_read_off__malformed_files_name_the_problem():
    with pytest.raises(ValueError, match=r"x.off, line 6: a face needs at least 3"):
        read_off(b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n2 0 1\n", "x.off")
    with pytest.raises(ValueError, match="outside 0..2"):
        read_off(b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 5\n", "x.off")
    with pytest.raises(ValueError, match="header says 3 vertices and 1 faces"):
        read_off(b"OFF\n3 1 0\n0 0 0\n", "x.off")
    with pytest.raises(ValueError, match="binary OFF"):
        read_off(b"OFF BINARY\n", "x.off")


def test_read_parts_obj__round_trips_parts_and_names_a_bad_vertex_line(tmp_path):
    from packbench.datasets.meshio import read_parts_obj, write_parts_obj

    rng = np.random.default_rng(0)
    tet = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])
    parts = [(rng.normal(size=(4, 3)), tet), (rng.normal(size=(4, 3)) + 5, tet)]
    path = write_parts_obj(tmp_path / "p.obj", parts)
    back = read_parts_obj(path)
    assert len(back) == 2
    for (v, f), (w, g) in zip(parts, back):
        np.testing.assert_allclose(w, v, rtol=1e-8)  # written with 9 significant digits
        np.testing.assert_array_equal(g, f)
    path.write_text(path.read_text().replace("\nv ", "\nv 0.5 0.25\nv ", 1))
    with pytest.raises(ValueError, match=r"p.obj: a vertex line has 2 coordinates, not 3"):
        read_parts_obj(path)
