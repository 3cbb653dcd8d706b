"""`epg encoders` and `epg embed`."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from epg.cli.main import main

pytestmark = pytest.mark.usefixtures("no_network")


def test_encoders_json_lists_all(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["encoders", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    for name in ("clip", "dinov2-vlad", "conse", "effnet-vlad", "rootsift-vlad"):
        assert name in rows
    assert rows["rootsift-vlad"]["weights_available"] is True
    assert rows["rootsift-vlad"]["map_fitted"] is True
    assert rows["conse"]["text"] is True and rows["conse"]["dim"] == 384
    assert "ImageNet" in rows["conse"]["note"]
    assert rows["clip"]["dim"] == 768 and rows["dinov2-vlad"]["dim"] == 512


def test_encoders_table(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["encoders"]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0].split()[:3] == ["encoder", "modality", "dim"]
    assert "rootsift-vlad" in out


def test_embed_conse_text_scores(capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("torch")
    skimage_data = pytest.importorskip("skimage.data")
    cat = Path(skimage_data.__file__).parent / "chelsea.png"
    assert main(["embed", "--encoder", "conse", "--device", "cpu", "--image", str(cat),
                 "--text", "a cat", "--text", "a car", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["images"][0]["dim"] == 384
    assert out["images"][0]["norm"] == pytest.approx(1.0, abs=1e-4)
    assert len(out["text_scores"]) == 2 and out["text_scores"][0] > out["text_scores"][1]


def test_embed_vlad_fits_on_given_images(tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(0)
    paths = []
    for n in range(3):
        image = cv2.resize(rng.integers(0, 256, (15, 20, 3), dtype=np.uint8), (160, 120))
        paths.append(tmp_path / f"im{n}.png")
        cv2.imwrite(str(paths[-1]), image)
    args = ["embed", "--encoder", "rootsift-vlad", "--option", "clusters=4",
            "--option", "image_size=[160,120]"]
    for p in paths:
        args += ["--image", str(p)]
    assert main([*args, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["fitted_on"] == "the 3 given image(s)"
    assert [r["dim"] for r in out["images"]] == [2, 2, 2]

    assert main(["embed", "--encoder", "rootsift-vlad", "--option", "clusters=4",
                 "--image", str(paths[0])]) == 2
    err = capsys.readouterr().err
    assert "pca_dim=0" in err and len(err.strip().splitlines()) == 1


def test_embed_errors_are_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["embed", "--encoder", "no-such", "--text", "x"]) == 2
    err = capsys.readouterr().err.strip()
    assert "unknown encoder 'no-such'" in err and len(err.splitlines()) == 1
    assert main(["embed", "--encoder", "rootsift-vlad", "--text", "x"]) == 2
    err = capsys.readouterr().err.strip()
    assert "no text tower" in err and len(err.splitlines()) == 1
