import manifold3d as m3d
import numpy as np
import pytest

from packbench.build.cut import CutError, cut_solid

SIZE = (0.32, 0.32, 0.15)


def _solid(p):
    mesh = m3d.Mesh(vert_properties=np.asarray(p.vertices, np.float32), tri_verts=np.asarray(p.faces, np.uint32))
    return m3d.Manifold(mesh)


@pytest.mark.parametrize("mode", ["planar", "voronoi", "jigsaw"])
@pytest.mark.parametrize("seed", [0, 1])
def test_cut_solid__volumes_sum_to_the_solid(mode, seed):
    pieces = cut_solid(SIZE, mode, 8, np.random.default_rng(seed))
    assert len(pieces) == 8
    assert sum(p.volume for p in pieces) == pytest.approx(np.prod(SIZE), rel=1e-9)
    assert all(p.volume == pytest.approx(p.cut_volume, rel=1e-12) for p in pieces)  # no gap asked


@pytest.mark.parametrize("mode", ["planar", "voronoi", "jigsaw"])
def test_cut_solid__pieces_lie_inside_the_box_and_do_not_overlap(mode):
    pieces = cut_solid(SIZE, mode, 8, np.random.default_rng(3))
    solids = [_solid(p) for p in pieces]
    for p in pieces:
        assert p.vertices.min() >= -1e-9 and np.all(p.vertices.max(axis=0) <= np.array(SIZE) + 1e-9)
    for i in range(len(solids)):
        for j in range(i + 1, len(solids)):
            assert (solids[i] ^ solids[j]).volume() <= 1e-9 * np.prod(SIZE), (i, j)


def test_cut_solid__a_gap_shrinks_each_piece_and_the_cut_still_sums_to_the_solid():
    pieces = cut_solid(SIZE, "voronoi", 8, np.random.default_rng(0), gap_m=0.001)
    assert sum(p.cut_volume for p in pieces) == pytest.approx(np.prod(SIZE), rel=1e-9)
    assert all(p.volume < p.cut_volume for p in pieces)
    solids = [_solid(p) for p in pieces]
    assert all((solids[i] ^ solids[j]).is_empty() for i in range(8) for j in range(i + 1, 8))


def test_cut_solid__jigsaw_pieces_are_not_all_convex_and_the_others_are():
    jig = cut_solid(SIZE, "jigsaw", 8, np.random.default_rng(0), tabs=1.0)
    assert any(not p.convex for p in jig)
    for p in jig:  # what `convex` claims is what the hull says
        s = _solid(p)
        assert p.convex == (s.hull().volume() - s.volume() <= 1e-6 * s.hull().volume())
    assert all(p.convex for p in cut_solid(SIZE, "voronoi", 8, np.random.default_rng(0)))
    assert all(p.convex for p in cut_solid(SIZE, "planar", 8, np.random.default_rng(0)))


def test_cut_solid__same_generator_state_same_pieces():
    a = cut_solid(SIZE, "planar", 6, np.random.default_rng(7))
    b = cut_solid(SIZE, "planar", 6, np.random.default_rng(7))
    assert all(np.array_equal(x.vertices, y.vertices) for x, y in zip(a, b))


def test_cut_solid__spread_zero_gives_similar_sizes():
    def ratio(spread):
        v = [p.volume for p in cut_solid(SIZE, "voronoi", 16, np.random.default_rng(0), spread=spread)]
        return max(v) / min(v)

    assert ratio(0.0) < ratio(1.0)


def test_cut_solid__refuses_an_unknown_mode_and_an_impossible_piece_size():
    with pytest.raises(CutError, match="'cubes' is not one of planar, voronoi, jigsaw"):
        cut_solid(SIZE, "cubes", 4, np.random.default_rng(0))
    with pytest.raises(CutError, match="planar: no admissible cut"):
        cut_solid(SIZE, "planar", 64, np.random.default_rng(0), min_extent_m=0.1)


@pytest.mark.parametrize("mode", ["voronoi", "jigsaw"])
def test_cut_solid__the_parts_are_convex_disjoint_and_make_up_the_piece(mode):
    for p in cut_solid(SIZE, mode, 8, np.random.default_rng(1), tabs=1.0, gap_m=0.0005):
        parts = [_solid(type(p)(v, f, 0.0, True, 0.0)) for v, f in p.parts]
        assert all(s.hull().volume() - s.volume() <= 1e-6 * s.hull().volume() for s in parts)
        assert sum(s.volume() for s in parts) == pytest.approx(p.volume, rel=1e-6)
        assert all((a ^ b).volume() <= 1e-9 for k, a in enumerate(parts) for b in parts[k + 1:])
