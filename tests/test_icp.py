"""ICP refinement: recovers known transforms, flags bad guesses, shares preprocessing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from boxroom import CAMERA, HIGH, LOW, camera, room_depth, room_points, room_sequence
from scipy.spatial.transform import Rotation

from epg.data.detect import open_sequence
from epg.errors import EpgError
from epg.geometry.camera import backproject
from epg.geometry.poses import pose_errors
from epg.tasks.icp import METHODS, IcpRefiner, frame_cloud

pytest.importorskip("small_gicp")


def moved(T: np.ndarray, metres: float, degrees: float, seed: int = 0) -> np.ndarray:
    """`T` displaced by `metres` along a random direction and rotated `degrees` about a random axis."""
    rng = np.random.default_rng(seed)
    axis, direction = rng.normal(size=(2, 3))
    P = np.eye(4)
    P[:3, :3] = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(degrees)).as_matrix()
    P[:3, 3] = direction / np.linalg.norm(direction) * metres
    return T @ P


class TestSynthetic:
    POSE = camera((1.5, 1.5, 1.4), (4.0, 3.0, 0.6))

    def query(self) -> np.ndarray:
        """The room seen from POSE (two walls and the floor), in camera coordinates."""
        return backproject(room_depth(self.POSE), CAMERA)

    @pytest.mark.parametrize(("method", "metres", "degrees"),
                             [("gicp", 0.2, 10.0), ("plane", 0.2, 10.0), ("icp", 0.1, 5.0),
                              ("vgicp", 0.05, 3.0)])
    def test_recovers_room_pose(self, method: str, metres: float, degrees: float) -> None:
        refiner = IcpRefiner(room_points(0.03), method=method, precise=True)  # type: ignore[arg-type]
        result = refiner.refine(self.query(), moved(self.POSE, metres, degrees))
        dt, da = pose_errors(result.T, self.POSE)
        assert result.accepted, result.reason
        assert dt[0] < 0.02 and da[0] < 1.0
        assert result.fitness > 0.9 and result.rmse < 0.03

    def test_far_guess_is_flagged(self) -> None:
        refiner = IcpRefiner(room_points(0.05))
        guess = camera((3.5, 0.5, 2.5), (0.0, 4.0, 0.0))
        result = refiner.refine(self.query(), guess)
        assert not result.accepted and result.reason
        np.testing.assert_array_equal(result.pose, guess)

    def test_refine_many_shares_preparation(self) -> None:
        refiner = IcpRefiner(room_points(0.05))
        prepared = refiner.prepare(self.query())
        guesses = np.stack([moved(self.POSE, 0.15, 8.0, seed=s) for s in range(3)])
        many = refiner.refine_many(prepared, guesses)
        assert len(many) == 3
        for result, guess in zip(many, guesses):
            single = refiner.refine(prepared, guess)
            np.testing.assert_allclose(result.T, single.T, atol=1e-9)
            np.testing.assert_array_equal(result.T_init, guess)

    def test_empty_query_rejected(self) -> None:
        result = IcpRefiner(room_points(0.1)).refine(np.zeros((0, 3)), self.POSE)
        assert not result.accepted and "empty" in (result.reason or "")

    def test_user_mistakes(self) -> None:
        with pytest.raises(EpgError, match="unknown ICP method"):
            IcpRefiner(room_points(0.1), method="ndt")  # type: ignore[arg-type]
        with pytest.raises(EpgError, match="needs a scene"):
            IcpRefiner(np.zeros((3, 3)))
        assert set(METHODS) == {"gicp", "vgicp", "icp", "plane"}

    def test_frame_cloud_is_camera_frame(self) -> None:
        seq = room_sequence(8)
        frame = seq.frame(3)
        points = frame_cloud(frame, voxel=0.05)
        world = points @ frame.pose[:3, :3].T + frame.pose[:3, 3]
        lo, hi = world.min(axis=0), world.max(axis=0)
        assert np.all(lo > LOW - 0.05) and np.all(hi < HIGH + 0.05)
        assert np.all(points[:, 2] > 0)


@pytest.mark.realdata
class TestRedKitchen:
    def test_recovers_known_transform(self, redkitchen: Path) -> None:
        frame = open_sequence(redkitchen).frame(0)
        scene = backproject(frame.depth(), frame.intrinsics, frame.pose, stride=2)
        refiner = IcpRefiner(scene)
        result = refiner.refine(frame_cloud(frame), moved(frame.pose, 0.2, 10.0))
        dt, da = pose_errors(result.T, frame.pose)
        assert result.accepted, result.reason
        assert dt[0] < 0.02 and da[0] < 1.0

    def test_bad_guess_flagged(self, redkitchen: Path) -> None:
        seq = open_sequence(redkitchen)
        frame = seq.frame(0)
        scene = backproject(frame.depth(), frame.intrinsics, frame.pose, stride=2)
        refiner = IcpRefiner(scene)
        guess = moved(frame.pose, 2.5, 120.0, seed=3)
        result = refiner.refine(frame_cloud(frame), guess)
        assert not result.accepted
        np.testing.assert_array_equal(result.pose, guess)


def test_align_scans_recovers_a_rescan_from_four_yaw_starts() -> None:
    from epg.tasks.icp import align_scans

    rng = np.random.default_rng(0)
    # an L-shaped room with furniture: walls, floor and two boxes (not symmetric under yaw)
    wall = [np.c_[rng.uniform(0, 6, 3000), np.zeros(3000), rng.uniform(0, 2.5, 3000)],
            np.c_[np.zeros(2000), rng.uniform(0, 4, 2000), rng.uniform(0, 2.5, 2000)],
            np.c_[rng.uniform(0, 6, 3000), rng.uniform(0, 4, 3000), np.zeros(3000)],
            np.c_[rng.uniform(1, 2, 800), rng.uniform(1, 1.8, 800), rng.uniform(0, 0.8, 800)],
            np.c_[rng.uniform(4, 5.5, 800), rng.uniform(2.5, 3.0, 800), rng.uniform(0, 1.5, 800)]]
    room = np.concatenate(wall)
    truth = np.eye(4)
    truth[:3, :3] = Rotation.from_euler("z", 172, degrees=True).as_matrix()
    truth[:3, 3] = [3.0, -1.0, 0.0]
    rescan = (room - truth[:3, 3]) @ truth[:3, :3]  # the room in a frame rotated by `truth`
    result = align_scans(room, rescan + rng.normal(scale=0.005, size=rescan.shape))
    dxyz, dang = pose_errors(result.T, truth)
    assert dxyz[0] < 0.05 and dang[0] < 1.0 and result.fitness > 0.8
