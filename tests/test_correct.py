"""Corrections from SLAM (`epg correct`): a map built on drifting odometry, corrected with the
true trajectory, is the map built from the true poses (docs/design.md section 26)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from places import FieldEncoder, build, walk
from scipy.spatial.transform import Rotation

from epg.cli.main import main
from epg.data.trajectory import Trajectory, read_trajectory
from epg.errors import DatasetError, EpgError
from epg.geometry.poses import pose_errors
from epg.geometry.trajectory import drifted, random_walk
from epg.graph.epg import EmbeddingPoseGraph
from epg.graph.storage import load_map, save_map
from epg.mapping.correct import correct_map
from epg.tasks.query import MapSearch
from epg.tasks.relocalize import simple_estimates
from epg.tasks.verdict import held_out_frames

FRAMES = 1500


def write_tum(path: Path, stamps: np.ndarray, poses: np.ndarray) -> Path:
    quats = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    rows = np.column_stack([stamps, poses[:, :3, 3], quats])
    lines = [" ".join(f"{v:.9f}" for v in row) for row in rows]
    path.write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(lines))
    return path


@pytest.fixture(scope="module")
def walks() -> dict:
    truth, stamps = random_walk(FRAMES, seed=4, bound=3.0)
    odometry = drifted(truth)
    encoder = FieldEncoder(0)
    return {"truth": truth, "stamps": stamps, "odometry": odometry, "encoder": encoder,
            "drift_sequence": walk(FRAMES, 4, true_poses=truth, poses=odometry),
            "true_map": build(walk(FRAMES, 4), encoder),
            "drift_map": build(walk(FRAMES, 4, true_poses=truth, poses=odometry), encoder)}


class TestCorrect:
    def test_the_drift_moves_the_map(self, walks: dict) -> None:
        dxyz, _ = pose_errors(walks["odometry"], walks["truth"])
        assert dxyz.max() > 0.5
        assert not np.array_equal(walks["drift_map"].frame_index, walks["true_map"].frame_index)

    def test_correcting_with_the_true_trajectory_gives_the_true_build(self, walks: dict) -> None:
        corrected, report = correct_map(walks["drift_map"], Trajectory(walks["stamps"], walks["truth"]),
                                        [walks["drift_sequence"]], {"localization": walks["encoder"]})
        truth = walks["true_map"]
        assert np.array_equal(corrected.frame_index, truth.frame_index)
        assert np.array_equal(corrected.keys, truth.keys)
        dxyz, dang = pose_errors(corrected.poses, truth.poses)
        assert dxyz.max() < 1e-3 and dang.max() < 0.01
        assert np.array_equal(corrected.embedding("localization"), truth.embedding("localization"))
        assert np.array_equal(corrected.edges, truth.edges)
        assert np.allclose(corrected.extras["heldout/pose"], truth.extras["heldout/pose"], atol=1e-6)
        assert 0 < report.reencoded_frames < len(truth) and not report.approximate
        assert report.reused_frames + report.reencoded_frames == len(truth)
        assert corrected.build["corrected"]["reencoded_frames"] == report.reencoded_frames

    def test_the_corrected_map_relocalizes_as_the_true_map_does(self, walks: dict) -> None:
        """Re-localization recall (top-1 node within 0.5 m and 30 deg of the true pose) of the
        true walk's held-out frames: the corrected map's equals the true map's, the drifting
        map's is lower."""
        corrected, _ = correct_map(walks["drift_map"], Trajectory(walks["stamps"], walks["truth"]),
                                   [walks["drift_sequence"]], {"localization": walks["encoder"]})
        held = held_out_frames(walks["true_map"])
        assert held is not None
        embeddings, poses, _ = held

        def recall(graph: EmbeddingPoseGraph) -> float:
            search = MapSearch(graph)
            found = np.stack([simple_estimates(search, e, k=1)[0].pose for e in embeddings])
            dxyz, dang = pose_errors(found, poses)
            return float(np.mean((dxyz <= 0.5) & (dang <= 30.0)))

        true, fixed, drifting = recall(walks["true_map"]), recall(corrected), recall(walks["drift_map"])
        assert len(embeddings) >= 20 and true > 0.5
        assert fixed == true and drifting < true, (true, fixed, drifting)

    def test_without_the_source_nodes_move_with_their_frames(self, walks: dict, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture) -> None:
        save_map(walks["drift_map"], tmp_path / "drift.epg")
        tum = write_tum(tmp_path / "corrected.tum", walks["stamps"], walks["truth"])
        assert main(["correct", str(tmp_path / "drift.epg"), str(tum), "-o", str(tmp_path / "out.epg")]) == 0
        assert "approximate" in capsys.readouterr().err
        out = load_map(tmp_path / "out.epg")
        assert out.build["corrected"]["approximate"] is True
        dxyz, _ = pose_errors(out.poses, walks["truth"][out.frame_index])
        assert dxyz.max() < 1e-6
        assert len(np.unique(out.keys, axis=0)) == len(out)
        assert "heldout/pose" not in out.extras and out.build["verdict"]

    def test_tum_trajectories_interpolate_between_stamps(self, walks: dict, tmp_path: Path) -> None:
        trajectory = read_trajectory(write_tum(tmp_path / "t.tum", walks["stamps"][::3], walks["truth"][::3]))
        poses, covered = trajectory.at(walks["stamps"][:-2])
        assert covered.all()
        dxyz, dang = pose_errors(poses, walks["truth"][:-2])
        assert dxyz.max() < 0.03 and np.percentile(dang, 99) < 1.0  # the walk turns back abruptly at its box
        assert dang[::3].max() < 1e-4
        _, outside = trajectory.at([walks["stamps"][-1] + 1.0])
        assert not outside.any()

    @pytest.mark.parametrize("text, problem", [("1 2 3\n", "8"), ("1 0 0 0 0 0 0 0\n", "unusable"),
                                               ("a b c d e f g h\n", "not numbers"), ("# none\n", "no pose")])
    def test_bad_trajectories_are_refused_with_their_line(self, tmp_path: Path, text: str, problem: str,
                                                          capsys: pytest.CaptureFixture) -> None:
        (tmp_path / "bad.tum").write_text(text)
        with pytest.raises(DatasetError, match=problem):
            read_trajectory(tmp_path / "bad.tum")

    @pytest.mark.parametrize("rows, problem", [(slice(0, 1), "one pose"), (slice(0, FRAMES // 2), "covers")])
    def test_a_trajectory_that_cannot_cover_the_map_is_refused(self, walks: dict, tmp_path: Path,
                                                              rows: slice, problem: str,
                                                              capsys: pytest.CaptureFixture) -> None:
        """One pose, or the first half of the walk: exit 2 with one line, nothing written (the
        map shrank from its nodes to the ones the trajectory covered before)."""
        save_map(walks["drift_map"], tmp_path / "drift.epg")
        tum = write_tum(tmp_path / "part.tum", walks["stamps"][rows], walks["truth"][rows])
        for extra in ([], ["--no-source"]):
            assert main(["correct", str(tmp_path / "drift.epg"), str(tum), "-o", str(tmp_path / "out.epg"),
                         *extra]) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and problem in err[0] and "part.tum" in err[0], err
            assert not (tmp_path / "out.epg").exists()
        with pytest.raises(EpgError, match=problem):
            correct_map(walks["drift_map"], read_trajectory(tum), [walks["drift_sequence"]],
                        {"localization": walks["encoder"]})
