import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from occdiff.shared.cube import (
    DEFAULT_GEOMETRY,
    FREE,
    OCCUPIED,
    UNKNOWN,
    CubeGeometry,
    from_bitplanes,
    pack_mask,
    packed_length,
    to_bitplanes,
    unpack_mask,
)
from occdiff.shared.errors import ConflictingVoxels, GeometryError, OccdiffError, ShapeMismatch


def test_default_geometry_is_the_prototypes():
    g = DEFAULT_GEOMETRY
    assert g.shape == (23, 64, 64)
    assert g.voxel_size == pytest.approx(0.1)
    assert g.z_below == pytest.approx(1.3)
    assert g.z_above == pytest.approx(1.0)
    assert g.extent == pytest.approx((6.4, 6.4, 2.3))
    assert packed_length(g.shape) == 23 * 64 * 64 // 8


def test_origin_for_center_is_lattice_aligned_and_nearest():
    g = DEFAULT_GEOMETRY
    origin = g.origin_for_center((1.04, -2.96, 1.0))
    assert origin == (10 - 32, -30 - 32, -3)
    cx, cy, cz = g.center_metres(origin)
    assert (cx, cy, cz) == pytest.approx((1.0, -3.0, 1.0))
    # the centre moved by less than half a voxel in every axis
    assert abs(cx - 1.04) <= 0.05 + 1e-9 and abs(cy + 2.96) <= 0.05 + 1e-9


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"shape": (0, 64, 64)}, "shape"),
        ({"shape": (23, 64)}, "shape"),
        ({"shape": (23.0, 64, 64)}, "shape"),
        ({"voxel_size": 0.0}, "voxel_size"),
        ({"voxel_size": float("nan")}, "voxel_size"),
        ({"z_below": -0.1}, "z_below"),
        ({"z_below": 5.0}, "z_below"),
        ({"shape": (1000, 1000, 1000)}, "shape"),
    ],
)
def test_bad_geometry_is_rejected_with_its_field(kwargs, field):
    with pytest.raises(GeometryError) as info:
        CubeGeometry(**kwargs)
    assert info.value.field == field
    assert isinstance(info.value, OccdiffError)


ternary = hnp.arrays(np.uint8, hnp.array_shapes(min_dims=3, max_dims=3, min_side=1, max_side=9),
                     elements=st.sampled_from([UNKNOWN, FREE, OCCUPIED]))


@given(ternary)
@settings(max_examples=60, deadline=None)
def test_bitplanes_roundtrip(cube):
    occ, fre = to_bitplanes(cube)
    assert len(occ) == packed_length(cube.shape) == len(fre)
    back = from_bitplanes(occ, fre, cube.shape)
    assert back.dtype == np.uint8
    np.testing.assert_array_equal(back, cube)


def test_unpack_rejects_wrong_length():
    with pytest.raises(ShapeMismatch, match="needs 2"):
        unpack_mask(b"\x00", (1, 3, 4))


def test_conflicting_voxels_are_rejected():
    occ = pack_mask(np.ones((1, 2, 4), bool))
    fre = pack_mask(np.eye(2, 4, dtype=bool)[None])
    with pytest.raises(ConflictingVoxels, match=r"2 voxel\(s\) marked both"):
        from_bitplanes(occ, fre, (1, 2, 4))


def test_to_bitplanes_rejects_other_values():
    with pytest.raises(GeometryError, match="found \\[7\\]"):
        to_bitplanes(np.full((1, 2, 2), 7, np.uint8))
