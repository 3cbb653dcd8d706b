"""A node's pixels from wherever they live (docs/design.md section 24): a bag written from a
generated world gives each node its real pixels and depth, the map's thumbnails answer when
the bag is gone, a bag map with a fused cloud re-localizes with icp-bundle, and no bag stays
open after a build."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("rosbags")

from epg.cli.main import main
from epg.data.bagwrite import BagRecipe, write_bag
from epg.data.folder import FolderSequence
from epg.data.views import FrameViews, frame_stamp
from epg.errors import DatasetError
from epg.graph.storage import load_map
from epg.graph.views import THUMBNAIL_BYTES, NodeViews
from epg.mapping import build
from epg.tasks.answers import floor_plan_answer
from epg.tasks.floorplan import floor_plan


def open_files(name: str) -> list[str]:
    """Paths of this process's open file descriptors that contain `name`."""
    found = []
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if name in target:
            found.append(target)
    return found


@pytest.fixture(scope="module")
def walk(small_world: Path) -> FolderSequence:
    return FolderSequence(small_world / "walk1")


@pytest.fixture(scope="module")
def bag(walk: FolderSequence, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_bag(walk, tmp_path_factory.mktemp("viewbag") / "robot.bag", BagRecipe())


@pytest.fixture(scope="module")
def bag_map(bag: Path) -> Path:
    """The bag's map: histogram embeddings (fast), a fused scene cloud, default thumbnails;
    the build must leave no handle of the bag open."""
    out = bag.parent / "robot.epg"
    build.main([bag], out, semantic="none", localization="color-histogram", scene_cloud=0.05,
               progress=False)
    assert open_files(bag.name) == []
    return out


class TestFrameViews:
    def test_bag_frames_are_the_worlds_pixels_and_depth(self, bag: Path, walk: FolderSequence) -> None:
        description = {"format": "rosbag", "root": str(bag), "image_topic": "/camera/color/image_raw",
                       "depth_topic": "/camera/aligned_depth_to_color/image_raw",
                       "camera_info_topic": "/camera/color/camera_info"}
        frame = walk.frame(57)
        stamp = round(frame.timestamp * 1e9) + 1_700_000_000 * 1_000_000_000
        frame_id = f"/camera/color/image_raw@{stamp // 10**9}.{stamp % 10**9:09d}"
        with FrameViews() as views:
            np.testing.assert_array_equal(views.image(description, frame_id), frame.image())
            np.testing.assert_allclose(views.depth(description, frame_id), frame.depth(), equal_nan=True)
            assert views.locator(description, frame_id) == f"{bag}#{frame_id}"
            with pytest.raises(DatasetError, match="no /camera/color/image_raw message with header stamp"):
                views.image(description, frame_id[:-3] + "123")
        assert open_files(bag.name) == []

    def test_bad_ids_and_missing_sources_are_one_line(self, tmp_path: Path) -> None:
        with pytest.raises(DatasetError, match="not a bag frame id"):
            frame_stamp("images/000001.jpg")
        assert frame_stamp("/cam@12.5") == ("/cam", 12_500_000_000)
        with FrameViews() as views, pytest.raises(DatasetError, match="source of the map's frames is "
                                                                   "not on this machine") as info:
            views.image({"format": "rosbag", "root": str(tmp_path / "gone.bag")}, "/c@1.0")
        assert "gone.bag" in str(info.value) and "\n" not in str(info.value)


class TestBagMap:
    def test_the_build_leaves_no_bag_handle_open(self, bag_map: Path, bag: Path) -> None:
        assert bag_map.is_file() and open_files(bag.name) == []

    def test_nodes_show_their_bag_pixels_and_time_span(self, bag_map: Path, walk: FolderSequence,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
        graph = load_map(bag_map)
        with NodeViews(graph) as views:
            for node in (0, len(graph) - 1):
                truth = walk.frame(int(graph.frame_index[node])).image()
                np.testing.assert_array_equal(views.image(node), truth)
                thumb = views.thumbnail(node)
                assert thumb is not None and max(thumb.shape[:2]) == 128
                small = cv2.resize(truth, thumb.shape[1::-1], interpolation=cv2.INTER_AREA)
                assert np.abs(small.astype(int) - thumb).mean() < 6
        assert main(["info", str(bag_map), "--json"]) == 0
        sequence = json.loads(capsys.readouterr().out)["sequences"][0]
        assert sequence["frames"] == [0, walk.num_frames]
        assert sequence["time_span_s"][0] == pytest.approx(1_700_000_000.0 + walk.frame(0).timestamp)

    def test_icp_bundle_relocalizes_on_the_bags_cloud(self, bag_map: Path, bag: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
        assert "scene_points" in load_map(bag_map).extras
        capsys.readouterr()
        assert main(["locate", str(bag_map), "--sequence", str(bag), "--frames", "200:230",
                     "--method", "icp-bundle", "--truth", "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["error_m"] < 0.3

    def test_a_map_copied_alone_still_shows_its_nodes(self, bag_map: Path, walk: FolderSequence,
                                                      tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
        pytest.importorskip("httpx")
        import httpx

        from epg.serve.server import ServerThread
        from epg.serve.service import MapService

        alone = tmp_path / "elsewhere" / "robot.epg"
        alone.parent.mkdir()
        shutil.copy(bag_map, alone)
        graph = load_map(alone)
        moved = tmp_path / "moved"
        with pytest.MonkeyPatch.context() as mp:
            mp.setitem(graph.sequences[0], "root", str(moved / "robot.bag"))
            with NodeViews(graph) as views:
                assert views.thumbnail(3) is not None and views.image(3).shape[:2] == (96, 128)
        service = MapService({"robot": alone}, device="cpu", warm=False)
        service.get("robot").graph.sequences[0]["root"] = str(moved / "robot.bag")
        with ServerThread(service) as server, httpx.Client(base_url=server.url, timeout=60) as client:
            reply = client.get("/api/maps/robot/nodes/3/image", params={"size": 128})
            assert reply.status_code == 200 and reply.headers["content-type"] == "image/jpeg"
        got = cv2.cvtColor(cv2.imdecode(np.frombuffer(reply.content, np.uint8), cv2.IMREAD_COLOR),
                           cv2.COLOR_BGR2RGB)
        truth = cv2.resize(walk.frame(int(graph.frame_index[3])).image(), (128, 96),
                           interpolation=cv2.INTER_AREA)
        assert np.abs(got.astype(int) - truth).mean() < 8
        grid = tmp_path / "grid.png"
        assert main(["query", str(alone), "--sequence", str(walk.root), "--frame", "40",
                     "--save-grid", str(grid), "-k", "3"]) == 0
        assert "not found" not in capsys.readouterr().err and grid.is_file()


class TestFloorPlan:
    def test_walls_from_the_cloud_and_none_without(self, bag_map: Path) -> None:
        graph = load_map(bag_map)
        plan = floor_plan(graph)
        assert plan is not None and plan.points == len(graph.extras["scene_points"])
        raster = cv2.imdecode(np.frombuffer(plan.png, np.uint8), cv2.IMREAD_UNCHANGED)
        assert raster.shape == (*plan.shape, 4)
        dark = (raster[..., 3] > 0) & (raster[..., :3].max(axis=2) < 200)
        assert 0.01 < dark.mean() < 0.5  # walls and furniture, not the whole floor
        del graph.extras["scene_points"]
        assert floor_plan(graph) is None and floor_plan_answer(None)["available"] is False


class TestThumbnailsCommand:
    def test_store_resize_and_remove(self, bag_map: Path, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
        copy = tmp_path / "m.epg"
        shutil.copy(bag_map, copy)
        assert main(["thumbnails", str(copy), "--px", "48"]) == 0
        assert "kB a node" in capsys.readouterr().err
        with NodeViews(load_map(copy)) as views:
            thumb = views.thumbnail(0)
            assert thumb is not None and max(thumb.shape[:2]) == 48
        assert main(["thumbnails", str(copy), "--px", "0"]) == 0
        assert THUMBNAIL_BYTES not in load_map(copy).extras
        assert main(["thumbnails", str(copy), "--px", "4"]) == 2
        assert "between 8 and 1024" in capsys.readouterr().err
