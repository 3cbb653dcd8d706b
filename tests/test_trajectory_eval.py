"""Trajectories as the SLAM field measures them: TUM/KITTI read and write, APE and RPE with
evo's definitions (checked against evo itself on the same files), bad files refused, and the
seeded odometry drift used by the loop-closure tests and benchmark."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from epg.cli.main import main
from epg.data.trajectory import Trajectory, read_trajectory, write_trajectory
from epg.errors import DatasetError
from epg.eval.trajectory import trajectory_error
from epg.geometry.poses import pose_errors
from epg.geometry.trajectory import random_drift, random_walk


def walk(n: int = 600, seed: int = 3) -> Trajectory:
    poses, stamps = random_walk(n, seed=seed)
    return Trajectory(stamps, poses, "walk")


def drifting(truth: Trajectory, seed: int = 0) -> Trajectory:
    return Trajectory(truth.stamps, random_drift(truth.poses, seed, 2.0, 1.0), "drift")


class TestReadWrite:
    @pytest.mark.parametrize("fmt", ["tum", "kitti"])
    def test_round_trip(self, tmp_path: Path, fmt: str) -> None:
        truth = walk(50)
        write_trajectory(truth, tmp_path / "t.txt", fmt)
        back = read_trajectory(tmp_path / "t.txt", "auto")
        assert len(back.stamps) == 50
        dt, da = pose_errors(back.poses, truth.poses)
        assert dt.max() < 1e-6 and da.max() < 1e-2  # degrees; arccos near 0 is coarse
        expected = truth.stamps if fmt == "tum" else np.arange(50.0)
        assert np.allclose(back.stamps, expected, atol=1e-6)


class TestAgainstEvo:
    """evo (a dev dependency) computes the same APE and RPE on the same files."""

    @pytest.mark.parametrize("align", ["se3", "sim3"])
    def test_ape_and_rpe_match_evo(self, tmp_path: Path, align: str) -> None:
        pytest.importorskip("evo")
        from evo.core import metrics, sync
        from evo.tools import file_interface

        truth = walk()
        write_trajectory(truth, tmp_path / "gt.tum")
        write_trajectory(drifting(truth), tmp_path / "est.tum")
        ours = trajectory_error(read_trajectory(tmp_path / "est.tum"), read_trajectory(tmp_path / "gt.tum"),
                                align)
        ref = file_interface.read_tum_trajectory_file(str(tmp_path / "gt.tum"))
        est = file_interface.read_tum_trajectory_file(str(tmp_path / "est.tum"))
        ref, est = sync.associate_trajectories(ref, est)
        est.align(ref, correct_scale=align == "sim3")
        ape = metrics.APE(metrics.PoseRelation.translation_part)
        ape.process_data((ref, est))
        assert abs(ours.ape_rmse_m - ape.get_statistic(metrics.StatisticsType.rmse)) < 1e-6
        for relation, value in ((metrics.PoseRelation.translation_part, ours.rpe_trans_rmse_m_per_m),
                                (metrics.PoseRelation.rotation_angle_deg, ours.rpe_rot_rmse_deg_per_m)):
            rpe = metrics.RPE(relation, delta=1.0, delta_unit=metrics.Unit.meters)
            rpe.process_data((ref, est))
            assert abs(value - rpe.get_statistic(metrics.StatisticsType.rmse)) < 1e-6
        assert ours.ape_rmse_m > 0.02  # the drift is there to measure

    def test_the_command_prints_the_same_numbers(self, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
        truth = walk()
        write_trajectory(truth, tmp_path / "gt.txt", "kitti")
        write_trajectory(drifting(truth), tmp_path / "est.txt", "kitti")
        assert main(["eval", "trajectory", str(tmp_path / "est.txt"), "--gt", str(tmp_path / "gt.txt"),
                     "--align", "sim3", "--json"]) == 0
        out = capsys.readouterr().out
        ours = trajectory_error(read_trajectory(tmp_path / "est.txt"), read_trajectory(tmp_path / "gt.txt"),
                                "sim3")
        assert f"{ours.ape_rmse_m}" in out.replace(" ", "")


class TestBadFiles:
    @pytest.mark.parametrize(("text", "problem"), [
        ("0 0 0 0 0 0 0 1\n1 nan 0 0 0 0 0 1\n", "not finite"),
        ("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 2\n", "not unit"),
        ("0 0 0 0 0 0 0 1\n0 1 0 0 0 0 0 1\n", "repeats a stamp"),
        ("0 0 0 0 0 0 1\n", "7 values"),
    ])
    def test_one_line_and_exit_2(self, tmp_path: Path, capsys: pytest.CaptureFixture, text: str,
                                 problem: str) -> None:
        bad = tmp_path / "bad.tum"
        bad.write_text(text)
        with pytest.raises(DatasetError, match=problem):
            read_trajectory(bad)
        write_trajectory(walk(20), tmp_path / "gt.tum")
        assert main(["eval", "trajectory", str(bad), "--gt", str(tmp_path / "gt.tum")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and problem in err[0] and "bad.tum" in err[0]

    def test_unrelated_stamps_are_refused(self, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
        truth = walk(20)
        write_trajectory(truth, tmp_path / "gt.tum")
        write_trajectory(Trajectory(truth.stamps + 100, truth.poses), tmp_path / "est.tum")
        assert main(["eval", "trajectory", str(tmp_path / "est.tum"), "--gt", str(tmp_path / "gt.tum")]) == 2
        assert "match" in capsys.readouterr().err


class TestRandomDrift:
    def test_seeded_and_of_the_asked_size(self) -> None:
        truth = walk(1800)
        a, b = random_drift(truth.poses, 1), random_drift(truth.poses, 1)
        assert np.array_equal(a, b) and not np.array_equal(a, random_drift(truth.poses, 2))
        length = float(np.linalg.norm(np.diff(truth.poses[:, :3, 3], axis=0), axis=1).sum())
        _, da = pose_errors(a, truth.poses)
        assert 0.5 * length <= da[-1] <= 1.5 * length  # 1 deg/m, its rate within 0.5-1.5x
        dt, _ = pose_errors(random_drift(truth.poses, 1, 2.0, 0.0), truth.poses)
        assert 0.001 * length < dt[-1] <= 0.02 * length + 1e-9
        assert np.allclose(a[0], truth.poses[0])

    def test_a_scale_error_stretches_every_step(self) -> None:
        """`scale_pct` adds a systematic part: each step that much too long or too short, on
        top of the same seed's random walk (which it leaves as it was)."""
        truth = walk(600)
        steps = np.linalg.norm(np.diff(truth.poses[:, :3, 3], axis=0), axis=1)
        plain = random_drift(truth.poses, 3, 0.0, 0.0)
        scaled = random_drift(truth.poses, 3, 0.0, 0.0, scale_pct=2.0)
        assert np.allclose(plain, truth.poses)
        ratio = np.linalg.norm(np.diff(scaled[:, :3, 3], axis=0), axis=1)[steps > 1e-6] / steps[steps > 1e-6]
        assert np.allclose(ratio, ratio[0]) and abs(abs(ratio[0] - 1.0) - 0.02) < 1e-9
        both = random_drift(truth.poses, 3, 2.0, 1.0, scale_pct=2.0)
        assert np.allclose(both[:, :3, :3], random_drift(truth.poses, 3, 2.0, 1.0)[:, :3, :3])
