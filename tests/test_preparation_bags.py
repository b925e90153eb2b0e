"""`helios prepare BAG`: the same benchmark folders as the raw tree, poses from /tf or a pose
topic, and bad bags refused with one line naming the file (exit 2), nothing half-written."""

from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("rosbags")

from _bag_helpers import STAMP_NS, raw_records, write_cloud  # noqa: E402
from helios_lpr.cli import app  # noqa: E402
from helios_lpr.io import list_sequences, load_sequence  # noqa: E402
from helios_lpr.io.bag_export import driver_records, write_raw_sequence_bag  # noqa: E402
from helios_lpr.io.bag_writer import BagWriter  # noqa: E402
from helios_lpr.preparation import PrepareOptions, prepare  # noqa: E402
from helios_lpr.preparation.bags import discover_bags, prepare_bags  # noqa: E402

FRAME_NS = 100_000_000


def _simulate_raw(folder, sessions: int, route_m: float):
    """`simulate --raw` of one Town place with all four HeLiPR sensors: the raw/ tree."""
    from helios_lpr.simulation import simulate
    from helios_lpr.simulation.presets import DatasetSpec, PlaceSpec

    spec = DatasetSpec(
        "mini",
        (PlaceSpec("test", "Town", "town", sessions, route_m, 110.0),),
        sensors=("Aeva", "Avia", "Ouster", "Velodyne"),
    )
    return simulate(spec, folder, progress=False, write_raw=True) / "raw"


@pytest.fixture(scope="module")
def simulated_raw(tmp_path_factory):
    """A 12 m simulated drive with all four HeLiPR sensors in the raw layouts (`simulate --raw`)."""
    return _simulate_raw(tmp_path_factory.mktemp("sim"), 1, 12.0)


def _scans(folder) -> dict[str, tuple[np.ndarray, list[np.ndarray]]]:
    return {
        s.name: (s.timestamps_ns, [np.fromfile(p, "<f4").reshape(-1, 4) for p in s.scan_paths])
        for s in list_sequences(folder)
    }


@pytest.mark.parametrize("storage", ["mcap", "ros1"])
def test_a_bag_of_a_simulated_drive_prepares_to_the_raw_trees_keyframes_and_points(
    simulated_raw, tmp_path, storage
):
    # Ouster original layout, Livox CustomMsg, Aeva File Player layout, Velodyne XYZIRT
    bag = tmp_path / ("Town01.bag" if storage == "ros1" else "Town01")
    write_raw_sequence_bag(simulated_raw / "Town01", bag, storage)
    prepare(simulated_raw, tmp_path / "from_raw", progress=False)
    workers = ["--workers", "2"] if storage == "ros1" else []  # bag sources go to processes
    result = CliRunner().invoke(
        app, ["prepare", str(bag), "--out", str(tmp_path / "from_bag"), "--no-progress", *workers]
    )
    assert result.exit_code == 0, result.output
    assert "Town01-Avia: 3 keyframes of 3 scans, undistorted, written" in result.output
    raw, from_bag = _scans(tmp_path / "from_raw"), _scans(tmp_path / "from_bag")
    assert sorted(from_bag) == ["Town01-Aeva", "Town01-Avia", "Town01-Ouster", "Town01-Velodyne"]
    for name, (stamps, scans) in raw.items():
        np.testing.assert_array_equal(from_bag[name][0], stamps)
        for ours, reference in zip(from_bag[name][1], scans, strict=True):
            assert np.abs(ours[:, :3] - reference[:, :3]).max() * 100.0 <= 1e-5  # metres
            np.testing.assert_allclose(ours[:, 3], reference[:, 3], atol=1e-6)
    for sequence in list_sequences(tmp_path / "from_bag"):  # evaluate reads these: the same
        reference = load_sequence(tmp_path / "from_raw" / sequence.name)
        np.testing.assert_allclose(sequence.poses, reference.poses, atol=1e-9)
        np.testing.assert_allclose(sequence.positions_m, reference.positions_m, atol=1e-9)
    rerun = CliRunner().invoke(
        app, ["prepare", str(bag), "--out", str(tmp_path / "from_bag"), "--no-progress"]
    )
    assert rerun.exit_code == 0 and rerun.output.count("skipped (already prepared)") == 4


# ------------------------------------------------------------------------------------- poses
def make_pose(translation_m: np.ndarray, rotvec: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    pose[:3, 3] = translation_m
    return pose


def _drive_pose(t_s: float) -> np.ndarray:
    """Base pose: forward at 8 m/s while turning at 0.4 rad/s."""
    return make_pose(np.array([8.0 * t_s, 0.5 * t_s**2, 0.0]), np.array([0.0, 0.0, 0.4 * t_s]))


MOUNT = make_pose(np.array([1.2, -0.3, 1.9]), np.array([0.02, -0.01, 0.3]))
ODOM_IN_MAP = make_pose(np.array([100.0, 50.0, 0.0]), np.array([0.0, 0.0, 1.0]))


def _posed_bag(path, storage, poses: str, frames: int = 4) -> np.ndarray:
    """Velodyne clouds in frame `velodyne`, base poses at 50 Hz as `poses` (tf, odometry or
    pose); returns the pose stamps."""
    rng = np.random.default_rng(5)
    stamps = STAMP_NS + np.arange(5 * frames + 1, dtype=np.int64) * 20_000_000
    with BagWriter(path, storage) as bag:
        bag.tf(STAMP_NS, "base_link", "velodyne", MOUNT, static=True)
        if poses == "tf":
            bag.tf(STAMP_NS, "map", "odom", ODOM_IN_MAP, static=True)
        for stamp in stamps:
            pose = _drive_pose((stamp - STAMP_NS) * 1e-9)
            if poses == "tf":
                bag.tf(int(stamp), "odom", "base_link", pose)
            elif poses == "pose":
                bag.pose_stamped("/pose", int(stamp), "odom", pose @ MOUNT)
            else:
                bag.odometry("/odom", int(stamp), "odom", "base_link", pose)
        for k in range(frames):
            records = raw_records("velodyne", rng)
            stamp = STAMP_NS + k * FRAME_NS
            write_cloud(bag, "/velodyne_points", records, "velodyne", "velodyne", stamp, "velodyne")
    return stamps


@pytest.mark.parametrize("storage", ["ros1", "sqlite3"])
def test_tf_is_chained_from_the_lidar_frame_to_the_root_and_interpolated(tmp_path, storage):
    bag = tmp_path / ("Yard01.bag" if storage == "ros1" else "Yard01")
    stamps = _posed_bag(bag, storage, "tf")
    (source,) = discover_bags([bag])
    assert source.folder_name == "Yard01-Velodyne"
    np.testing.assert_array_equal(source.trajectory.stamps_ns, stamps)
    expected = np.stack([ODOM_IN_MAP @ _drive_pose((s - STAMP_NS) * 1e-9) @ MOUNT for s in stamps])
    np.testing.assert_allclose(source.trajectory.poses, expected, atol=1e-9)
    middle = source.trajectory.interpolate(np.array([STAMP_NS + 10_000_000]))[0]
    assert np.linalg.norm(middle[:3, 3] - (expected[0, :3, 3] + expected[1, :3, 3]) / 2) < 1e-3


@pytest.mark.parametrize(
    "kind, topic, storage", [("odometry", "/odom", "mcap"), ("pose", "/pose", "ros1")]
)
def test_a_pose_topic_gives_the_lidar_poses_odometry_through_tf_static(
    tmp_path, kind, topic, storage
):
    # Odometry: base_link poses, carried to `velodyne` by /tf_static; PoseStamped: LiDAR poses
    bag = tmp_path / ("Yard01.bag" if storage == "ros1" else "Yard01")
    stamps = _posed_bag(bag, storage, kind)
    (source,) = discover_bags([bag], poses_topic=topic)
    expected = np.stack([_drive_pose((s - STAMP_NS) * 1e-9) @ MOUNT for s in stamps])
    np.testing.assert_allclose(source.trajectory.poses, expected, atol=1e-9)
    options = PrepareOptions(keyframe_m=0.0)
    reports = prepare_bags([bag], tmp_path / "out", options, poses_topic=topic, progress=False)
    assert reports[0].keyframes == 4 and reports[0].undistorted


def test_sensors_come_from_the_layout_then_the_frame_id_else_generic_with_a_note(tmp_path):
    bag = tmp_path / "Yard01"
    rng = np.random.default_rng(13)
    with BagWriter(bag, "mcap") as writer:
        for frame in ("pandar_top", "base_scan"):
            writer.tf(STAMP_NS, "map", frame, np.eye(4))
            writer.tf(STAMP_NS + FRAME_NS, "map", frame, np.eye(4))
        records = raw_records("velodyne", rng)
        write_cloud(writer, "/hesai/points", records, "velodyne", "hesai", STAMP_NS, "pandar_top")
        generic = np.zeros(50, [("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
        generic["x"] = rng.uniform(5, 20, 50)
        writer.pointcloud2("/scan/points", STAMP_NS, "base_scan", generic)
    hesai, generic_source = discover_bags([bag])
    assert (hesai.folder_name, generic_source.folder_name) == ("Yard01-Hesai", "Yard01-Lidar")
    assert hesai.timed and "generic preprocessing" in hesai.note and not hesai.livox
    assert not generic_source.timed and "not undistorted" in generic_source.note
    velodyne = discover_bags([bag], topics=["/hesai/points"], sensor="Velodyne")[0]
    assert velodyne.folder_name == "Yard01-Velodyne" and velodyne.note == ""


def test_kiss_icp_odometry_gives_poses_when_the_bag_has_none(tmp_path):
    pytest.importorskip("kiss_icp")
    from helios_lpr.io.poses import load_helipr_gt
    from helios_lpr.simulation import simulate
    from helios_lpr.simulation.presets import DatasetSpec, PlaceSpec

    spec = DatasetSpec(
        "odometry",
        (PlaceSpec("test", "Yard", "town", 1, 20.0, 110.0),),
        sensors=("Velodyne",),
        keyframe_m=0.05,
    )  # fmt: skip (every 10 Hz frame)
    root = simulate(spec, tmp_path / "sim", progress=False, write_raw=True)
    bag = tmp_path / "Yard01.mcap"
    write_raw_sequence_bag(root / "raw" / "Yard01", bag, "mcap")
    (source,) = discover_bags([bag], odometry="kiss-icp")
    gt_stamps, gt_poses = load_helipr_gt(root / "raw" / "Yard01" / "LiDAR_GT" / "Velodyne_gt.txt")
    truth = dict(zip(gt_stamps.tolist(), gt_poses, strict=True))
    true = np.stack([truth[int(s)] for s in source.trajectory.stamps_ns])
    true = np.linalg.inv(true[0]) @ true  # (K, 4, 4) in the first scan's frame, as kiss-icp's
    length_m = np.linalg.norm(np.diff(true[:, :3, 3], axis=0), axis=1).sum()
    error_xy_m = np.linalg.norm(source.trajectory.poses[-1, :2, 3] - true[-1, :2, 3])
    assert length_m > 15.0 and error_xy_m < 0.03 * length_m
    result = _cli(bag, tmp_path / "out", "--odometry", "kiss-icp")
    assert result.exit_code == 0 and "Yard01-Velodyne" in result.output, result.output


# --------------------------------------------------------------------------------- bad input
def _cli(bag, out, *extra):
    arguments = ["prepare", str(bag), "--out", str(out), "--no-progress", *extra]
    return CliRunner().invoke(app, arguments)


def _assert_refused(result, out, *words):
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    for word in words:
        assert word in lines[0], lines[0]
    assert not out.exists() or not [p for p in out.iterdir() if p.name != ".partial"]


def _velodyne_bag(path, storage="mcap", stamps=(0, 1, 2), topics=("/velodyne_points",),
                  edit=None):  # fmt: skip
    rng = np.random.default_rng(6)
    with BagWriter(path, storage) as bag:
        for k in range(4):
            bag.tf(STAMP_NS + k * FRAME_NS, "map", "velodyne", _drive_pose(k * 0.1))
        for index, k in enumerate(stamps):
            for topic in topics:
                records = raw_records("velodyne", rng)
                if edit is not None:
                    records = edit(index, records)
                stamp = STAMP_NS + k * FRAME_NS
                write_cloud(bag, topic, records, "velodyne", "velodyne", stamp, "velodyne")


@pytest.mark.parametrize("name, storage", [("Yard01.bag", "ros1"), ("Yard01.mcap", "mcap"),
                                           ("Yard01.db3", "sqlite3")])  # fmt: skip
@pytest.mark.parametrize("keep", [0.5, 0.98])
def test_a_truncated_bag_is_refused_in_one_line(tmp_path, name, storage, keep):
    bag = tmp_path / name
    _velodyne_bag(bag, storage)
    data = bag.read_bytes()
    bag.write_bytes(data[: int(len(data) * keep)])
    _assert_refused(_cli(bag, tmp_path / "out"), tmp_path / "out", name)


def test_a_bag_without_a_point_cloud_lists_its_topics(tmp_path):
    bag = tmp_path / "Yard01"
    with BagWriter(bag, "mcap") as writer:
        writer.odometry("/odom", STAMP_NS, "odom", "base_link", np.eye(4))
    _assert_refused(
        _cli(bag, tmp_path / "out"), tmp_path / "out",
        "no PointCloud2 or Livox CustomMsg topic", "/odom (nav_msgs/msg/Odometry)",
    )  # fmt: skip


def test_stamps_going_backwards_are_refused_naming_the_message(tmp_path):
    bag = tmp_path / "Yard01"
    records = raw_records("velodyne", np.random.default_rng(8))
    with BagWriter(bag, "mcap") as writer:
        writer.tf(STAMP_NS, "map", "velodyne", np.eye(4))
        for index, k in enumerate((0, 2, 1)):  # received in order, header stamps out of order
            packed = driver_records(records, "velodyne", "velodyne", STAMP_NS + k * FRAME_NS)
            stamp, received = STAMP_NS + k * FRAME_NS, STAMP_NS + index * FRAME_NS
            writer.pointcloud2("/velodyne_points", stamp, "velodyne", packed, log_ns=received)
    _assert_refused(_cli(bag, tmp_path / "out"), tmp_path / "out", "message 2", "backwards")


def test_two_topics_claiming_one_sensor_are_refused(tmp_path):
    bag = tmp_path / "Yard01"
    _velodyne_bag(bag, topics=("/front/points", "/rear/points"))
    _assert_refused(
        _cli(bag, tmp_path / "out"), tmp_path / "out", "/front/points", "/rear/points",
        "claim sensor Velodyne",
    )  # fmt: skip
    ok = _cli(bag, tmp_path / "out", "--topic", "/rear/points", "--sensor", "VLP")
    assert ok.exit_code == 0 and "Yard01-VLP" in ok.output and "generic preprocessing" in ok.output


def test_empty_and_all_nan_clouds_are_refused_and_partial_nan_rows_dropped(tmp_path):
    def empty_second(index, records):
        return records[:0] if index == 1 else records

    def nan_second(index, records):
        records = records.copy()
        records["x"][: 1 if index != 1 else len(records)] = np.nan
        return records

    for name, edit in (("Empty01", empty_second), ("Nan01", nan_second)):
        bag = tmp_path / name
        _velodyne_bag(bag, edit=edit)
        out = tmp_path / f"out_{name}"
        _assert_refused(_cli(bag, out, "--keyframe-m", "0"), out, name, "message 1", "no finite")
    bag = tmp_path / "Yard01"
    _velodyne_bag(bag, edit=lambda index, records: nan_second(0, records))
    assert _cli(bag, tmp_path / "out", "--keyframe-m", "0").exit_code == 0


def test_firing_times_in_another_unit_are_refused_not_undistorted(tmp_path):
    def milliseconds(index, records):
        records = records.copy()
        records["time"] *= 1000.0
        return records

    bag = tmp_path / "Yard01"
    _velodyne_bag(bag, edit=milliseconds)
    _assert_refused(_cli(bag, tmp_path / "out"), tmp_path / "out", "beyond one sweep")
    assert _cli(bag, tmp_path / "out", "--no-undistort").exit_code == 0


# ------------------------------------------------------------------- evaluate: bag == raw tree
@pytest.fixture(scope="module")
def two_session_raw(tmp_path_factory):
    """Two 20 m sessions of one place with all four HeLiPR sensors (`simulate --raw`)."""
    return _simulate_raw(tmp_path_factory.mktemp("sim2"), 2, 20.0)


def _evaluate(root) -> dict:
    import json

    overlap = root / "overlap_Town.npz"
    for arguments in (
        ["overlap", str(root), "--place", "Town", "--out", str(overlap)],
        ["evaluate", str(root), "--place", "Town", "--overlap", str(overlap), "--method", "solid",
         "--json", str(root / "solid.json")],
    ):  # fmt: skip
        result = CliRunner().invoke(app, arguments)
        assert result.exit_code == 0, result.output
    return json.loads((root / "solid.json").read_text())


@pytest.mark.slow
def test_evaluate_gives_identical_tables_on_bag_and_raw_tree_prepared_folders(
    two_session_raw, tmp_path
):
    # Ouster original layout, Livox CustomMsg, Aeva File Player layout, Velodyne XYZIRT, /tf
    prepare(two_session_raw, tmp_path / "from_raw", progress=False)
    reference = _evaluate(tmp_path / "from_raw")
    cells = [v for widths in reference["table"].values() for v in widths.values() if v]
    assert cells, "Table I cells: session 01 of Ouster and Aeva as databases, session 02 queries"
    for storage, suffix in (("mcap", ".mcap"), ("ros1", ".bag")):
        bags = [write_raw_sequence_bag(two_session_raw / s, tmp_path / storage / f"{s}{suffix}",
                                       storage) for s in ("Town01", "Town02")]  # fmt: skip
        out = tmp_path / f"from_{storage}"
        result = CliRunner().invoke(
            app, ["prepare", *map(str, bags), "--out", str(out), "--no-progress"]
        )
        assert result.exit_code == 0, result.output
        assert sorted(s.name for s in list_sequences(out)) == sorted(
            s.name for s in list_sequences(tmp_path / "from_raw"))  # fmt: skip
        evaluated = _evaluate(out)
        assert evaluated["table"] == reference["table"], storage
        assert evaluated["pairs"] == reference["pairs"], storage
    print({s: {w: v[:5] for w, v in widths.items()} for s, widths in reference["table"].items()})
