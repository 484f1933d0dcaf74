"""rmw_zenoh's wire formats without a network: golden keys and type hashes per distro, the
attachment in both layouts (checked against Zenoh's own serializer), liveliness tokens, the CDR
codec and the binary octree (checked against OctoMap's reader when pyoctomap is installed)."""

from __future__ import annotations

import numpy as np
import pytest
from rmw_zenoh_writer import DDS, HASHES

from occdiff.client.ros2.attachment import Attachment
from occdiff.client.ros2.keys import LivelinessToken, Qos, dds_type_name, parse_liveliness, topic_key
from occdiff.client.ros2.messages import MARKER_ARRAY, OCTOMAP, POINTCLOUD2, codec
from occdiff.client.ros2.octree import binary_octree, read_binary_octree
from occdiff.shared.errors import ConfigError, DataError


@pytest.mark.parametrize("distro", ["jazzy", "kilted", "rolling"])
@pytest.mark.parametrize("msgtype", sorted(HASHES))
def test_type_hashes_are_pinned(distro, msgtype):
    assert codec(distro).type_hash(msgtype) == HASHES[msgtype]
    if msgtype in DDS:
        assert dds_type_name(msgtype) == DDS[msgtype]


PC2_JAZZY = "RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5"
OCTOMAP_JAZZY = "RIHS01_9891a19a05b70ec20aa8f45db3f8300b9ab80afff32c61c549d25087da9625b0"
MARKERS_JAZZY = "RIHS01_86cb8800b6fb05b5eff1abd7a56f62a5641d3ae9a1c29e78e67e704f1d067dcf"
TF_JAZZY = "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"


@pytest.mark.parametrize(("distro", "pc2", "octomap", "markers", "tf"), [
    ("humble",) + ("TypeHashNotSupported",) * 4,
    ("jazzy", PC2_JAZZY, OCTOMAP_JAZZY, MARKERS_JAZZY, TF_JAZZY),
    ("kilted", PC2_JAZZY, OCTOMAP_JAZZY, MARKERS_JAZZY, TF_JAZZY),
    ("rolling", PC2_JAZZY, OCTOMAP_JAZZY, MARKERS_JAZZY, TF_JAZZY),
])
def test_golden_keys_of_occdiffs_topics_per_distro(distro, pc2, octomap, markers, tf):
    """The exact data keys ``occdiff ros`` reads and writes with its default topics, written out."""
    c = codec(distro)
    assert topic_key(0, "/ouster/points", POINTCLOUD2, c.type_hash(POINTCLOUD2)) == (
        f"0/ouster/points/sensor_msgs::msg::dds_::PointCloud2_/{pc2}")
    assert topic_key(0, "/tf_static", "tf2_msgs/msg/TFMessage", c.type_hash("tf2_msgs/msg/TFMessage")) == (
        f"0/tf_static/tf2_msgs::msg::dds_::TFMessage_/{tf}")
    assert topic_key(0, "/occdiff/map", POINTCLOUD2, c.type_hash(POINTCLOUD2)) == (
        f"0/occdiff/map/sensor_msgs::msg::dds_::PointCloud2_/{pc2}")
    assert topic_key(0, "/occdiff/octomap", OCTOMAP, c.type_hash(OCTOMAP)) == (
        f"0/occdiff/octomap/octomap_msgs::msg::dds_::Octomap_/{octomap}")
    assert topic_key(0, "/occdiff/frontiers", MARKER_ARRAY, c.type_hash(MARKER_ARRAY)) == (
        f"0/occdiff/frontiers/visualization_msgs::msg::dds_::MarkerArray_/{markers}")


def test_humble_has_no_type_hashes():
    assert codec("humble").type_hash(POINTCLOUD2) == "TypeHashNotSupported"


def test_golden_data_keys():
    assert topic_key(0, "/chatter", "std_msgs/msg/String", HASHES["std_msgs/msg/String"]) == (
        "0/chatter/std_msgs::msg::dds_::String_/"
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18")
    assert topic_key(7, "/ouster/points/", POINTCLOUD2, "TypeHashNotSupported") == (
        "7/ouster/points/sensor_msgs::msg::dds_::PointCloud2_/TypeHashNotSupported")
    for bad in ("", "/", "/a b", "/x/*"):
        with pytest.raises(ConfigError):
            topic_key(0, bad, POINTCLOUD2, "h")
    with pytest.raises(ConfigError, match="domain"):
        topic_key(300, "/a", POINTCLOUD2, "h")


def test_golden_liveliness_tokens():
    node = LivelinessToken(0, "aabbcc", 0, 0, "NN", "occdiff")
    assert node.key() == "@ros2_lv/0/aabbcc/0/0/NN/%/%/occdiff"
    pub = LivelinessToken(0, "aabbcc", 0, 3, "MP", "talker", "/demo", topic="/chatter",
                          type_name="std_msgs::msg::dds_::String_", type_hash="RIHS01_df", qos=Qos())
    assert pub.key() == "@ros2_lv/0/aabbcc/0/3/MP/%/%demo/talker/%chatter/std_msgs::msg::dds_::String_/RIHS01_df/::,10:,:,:,,"
    static = Qos(reliability=1, durability=1, history=1, depth=1)
    assert static.key() == ":1:,1:,:,:,,"
    assert Qos(reliability=2, depth=5).key() == "2::,5:,:,:,,"
    assert Qos(depth=42).key() == "::,:,:,:,,"  # rmw_zenoh's own default depth is left out
    back = parse_liveliness(pub.key())
    assert back == pub
    assert parse_liveliness(node.key()) == node
    for bad in ("@ros2_lv/0/z/0/0/XX/%/%/n", "other/0/z/0/0/NN/%/%/n", "@ros2_lv/0/z/0/0/MP/%/%/n"):
        with pytest.raises(ConfigError):
            parse_liveliness(bad)


def test_attachment_layouts_match_zenohs_serializer():
    import zenoh.ext as ze

    a = Attachment(42, 1_700_000_000_123_456_789, bytes(range(16)))
    plain = ze.z_serialize((ze.Int64(42), ze.Int64(1_700_000_000_123_456_789), bytes(range(16)))).to_bytes()
    labelled = ze.z_serialize(("sequence_number", ze.Int64(42), "source_timestamp",
                               ze.Int64(1_700_000_000_123_456_789), "source_gid", bytes(range(16)))).to_bytes()
    assert len(plain) == 33 and a.encode() == plain
    assert a.encode_labelled() == labelled
    assert Attachment.decode(plain) == a and Attachment.decode(labelled) == a
    for bad in (b"", b"\x00" * 32, plain[:-1], labelled[:-3], b"\x0fsequence_numberXX"):
        with pytest.raises(DataError):
            Attachment.decode(bad)


@pytest.mark.parametrize("distro", ["humble", "jazzy"])
def test_codec_roundtrips_our_messages(distro):
    c = codec(distro)
    cloud = c.map_cloud(np.arange(12.0).reshape(4, 3), [0.9, 0.8, 0.7, 0.6], [1, 0, 1, 0], "map", 12.25)
    raw = c.encode(cloud)
    assert raw[:4] == b"\x00\x01\x00\x00"  # CDR little-endian encapsulation header
    xyz, p, obs = c.map_cloud_arrays(c.decode(raw, POINTCLOUD2))
    np.testing.assert_allclose(xyz, np.arange(12.0).reshape(4, 3))
    np.testing.assert_allclose(p, [0.9, 0.8, 0.7, 0.6], rtol=1e-6)
    assert obs.tolist() == [True, False, True, False]
    m = c.decode(c.encode(c.frontier_markers([[1, 2, 3]], "map", 1.0)), MARKER_ARRAY)
    assert [mk.action for mk in m.markers] == [3, 0] and m.markers[1].points[0].y == 2.0
    o = c.decode(c.encode(c.octomap(b"\x01\x02", 0.1, "map", 1.0)), OCTOMAP)
    assert o.binary and o.id == "OcTree" and o.data.tobytes() == b"\x01\x02"


def test_malformed_cdr_is_a_data_error():
    c = codec("jazzy")
    raw = c.encode(c.pointcloud2(np.zeros((10, 3)), "lidar", 1.0))
    for bad in (b"", b"\xff\xff\x00\x00" + raw[4:], raw[:40]):
        with pytest.raises(DataError, match="PointCloud2"):
            c.decode(bad, POINTCLOUD2)


def _cube(lo, n):
    g = np.stack(np.meshgrid(*(np.arange(n),) * 3, indexing="ij"), -1).reshape(-1, 3)
    return g + np.asarray(lo)


def test_binary_octree_roundtrip_and_pruning():
    rng = np.random.default_rng(0)
    occ = np.unique(rng.integers(-40, 40, (3000, 3)), axis=0)
    free = _cube((100, -8, 0), 8)  # one aligned 8^3 block: pruned to a single leaf
    data = binary_octree(occ, free)
    o, f = read_binary_octree(data)
    assert {tuple(v) for v in o} == {tuple(v) for v in occ}
    assert {tuple(v) for v in f} == {tuple(v) for v in free}
    assert binary_octree(np.zeros((0, 3)), np.zeros((0, 3))) == b""
    with pytest.raises(DataError, match="key range"):
        binary_octree([[40000, 0, 0]], [])


def test_binary_octree_reads_in_octomap(tmp_path):
    pyoctomap = pytest.importorskip("pyoctomap")
    rng = np.random.default_rng(1)
    occ = np.unique(rng.integers(-30, 30, (2000, 3)), axis=0)
    free = _cube((64, 0, 0), 8)
    data = binary_octree(occ, free)
    words = np.frombuffer(data, "<u2")
    size = 1 + sum(int((((words >> (2 * c)) & 3) != 0).sum()) for c in range(8))
    path = tmp_path / "t.bt"
    path.write_bytes(b"# Octomap OcTree binary file\nid OcTree\nsize %d\nres 0.1\ndata\n" % size + data)
    tree = pyoctomap.OcTree(str(path).encode())
    assert tree.size() == size
    n_occ = n_free = 0
    for leaf in tree.begin_leafs():
        n = 8 ** (16 - leaf.getDepth())
        if tree.isNodeOccupied(leaf):
            n_occ += n
        else:
            n_free += n
    assert (n_occ, n_free) == (len(occ), len(free))
    assert all(tree.isNodeOccupied(tree.search(list((v + 0.5) * 0.1))) for v in occ[:100])
