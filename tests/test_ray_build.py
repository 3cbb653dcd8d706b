"""`epg build --ray`: the encoding stage on a local Ray cluster gives the same map bytes."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from hardening import assert_same_bytes

from epg.cli.main import main


@pytest.fixture(scope="session")
def ray_cluster() -> Iterator[None]:
    """A 2-CPU Ray cluster on 127.0.0.1 for the session, shut down after it."""
    ray = pytest.importorskip("ray")
    pytest.importorskip("ray.data")
    ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1",
             log_to_driver=False, configure_logging=False)
    try:
        yield
    finally:
        ray.shutdown()


def build_both(dataset: Path, tmp_path: Path, *extra: str) -> tuple[bytes, bytes]:
    """The same build locally and on Ray, with the weight-free encoder (torch encoders give the
    same bytes only with the same kernels and thread counts in the actors as on the driver)."""
    extra = ("--semantic", "none", "--localization", "color-histogram", *extra)
    local, remote = tmp_path / "local.epg", tmp_path / "ray.epg"
    assert main(["build", str(dataset), "-o", str(local), "--quiet", *extra]) == 0
    assert main(["build", str(dataset), "-o", str(remote), "--quiet", "--ray", "--ray-workers", "2",
                 *extra]) == 0
    return local.read_bytes(), remote.read_bytes()


class TestRayBuild:
    def test_generated_world_equals_local_build(self, ray_cluster: None, small_world: Path,
                                                tmp_path: Path) -> None:
        local, remote = build_both(small_world / "walk1", tmp_path, "--batch-size", "8")
        assert_same_bytes(local, remote)

    @pytest.mark.realdata
    def test_redkitchen_equals_local_build(self, ray_cluster: None, redkitchen: Path,
                                           tmp_path: Path) -> None:
        local, remote = build_both(redkitchen, tmp_path, "--frames", "0:500")
        assert_same_bytes(local, remote)

    def test_without_ray_says_what_to_install(self, monkeypatch: pytest.MonkeyPatch,
                                              tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
        import builtins

        real_import = builtins.__import__

        def no_ray(name: str, *args: object, **kwargs: object) -> object:
            if name == "ray" or name.startswith("ray."):
                raise ImportError("No module named 'ray'")
            return real_import(name, *args, **kwargs)  # type: ignore[arg-type]

        from test_cli_build import write_folder_dataset

        data = write_folder_dataset(tmp_path / "d", n=30)
        monkeypatch.setattr(builtins, "__import__", no_ray)
        assert main(["build", str(data), "-o", str(tmp_path / "m.epg"), "--quiet", "--ray"]) == 2
        assert "pip install 'epg[ray]'" in capsys.readouterr().err
        assert not (tmp_path / "m.epg").exists()

    def test_a_frame_the_cluster_cannot_read_is_one_line(self, ray_cluster: None, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture) -> None:
        """An image missing when the actors read it: exit 2 with the file named, no traceback
        and no map."""
        from test_cli_build import write_folder_dataset

        data = write_folder_dataset(tmp_path / "d", n=30)
        for image in (data / "images").iterdir():
            image.unlink()
        out = tmp_path / "m.epg"
        assert main(["build", str(data), "-o", str(out), "--quiet", "--ray", "--semantic", "none",
                     "--localization", "color-histogram", "--thumbnails", "0"]) == 2
        err = capsys.readouterr().err
        assert "on the Ray cluster" in err and "image file is missing" in err and "Traceback" not in err
        assert not out.exists()
