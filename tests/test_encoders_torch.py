"""Neural encoders on CPU without network: effnet-vlad, conse, dinov2-vlad (random tiny ViT),
clip (tiny random open_clip model saved to disk and loaded through the real code), devices."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from epg.encoders.base import create_encoder, encoder_from_saved  # noqa: E402
from epg.encoders.device import select_device  # noqa: E402
from epg.errors import EncoderError  # noqa: E402


@pytest.fixture(autouse=True)
def offline(no_network: None, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """No network, and the weight caches pointed at an empty folder."""
    import huggingface_hub.constants as hf_constants

    monkeypatch.setattr(hf_constants, "HF_HUB_CACHE", str(tmp_path / "hf-cache"))
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch-home"))
    monkeypatch.delenv("EPG_DINOV2_WEIGHTS", raising=False)
    monkeypatch.delenv("EPG_CLIP_WEIGHTS", raising=False)
    monkeypatch.delenv("EPG_DEVICE", raising=False)


def photos() -> list[np.ndarray]:
    data = pytest.importorskip("skimage.data")
    return [data.chelsea(), data.coffee(), data.astronaut(), data.rocket()]


# --- device ------------------------------------------------------------------------------
def test_device_selection(monkeypatch: pytest.MonkeyPatch) -> None:
    assert select_device("cpu").type == "cpu"
    monkeypatch.setenv("EPG_DEVICE", "cpu")
    assert select_device().type == "cpu"
    with pytest.raises(EncoderError, match="invalid device"):
        select_device("not-a-device")
    if not torch.cuda.is_available():
        with pytest.raises(EncoderError, match="CUDA is not available"):
            select_device("cuda")


# --- effnet-vlad -------------------------------------------------------------------------
def test_effnet_vlad_round_trip_and_self_retrieval() -> None:
    images = photos()
    enc = create_encoder("effnet-vlad", device="cpu", image_size=[224, 160], clusters=8)
    assert enc.descriptor_dim == 320 and enc.needs_prior_fit
    enc.fit_prior(images)
    node = enc.fit_map(enc.map_features(images))
    assert node.shape == (4, 3) and enc.dim == 3
    emb = enc.encode(images)
    assert np.allclose(emb, node, atol=1e-5)
    assert np.array_equal(np.argmax(emb @ emb.T, axis=1), np.arange(4))
    again = encoder_from_saved(enc.describe(), enc.state_dict(), device="cpu", batch_size=1)
    assert np.array_equal(again.encode(images), emb)
    with pytest.raises(EncoderError, match="block"):
        create_encoder("effnet-vlad", block=17)
    early = create_encoder("effnet-vlad", device="cpu", block=10, image_size=[64, 48])
    assert early.descriptor_dim == 112
    assert early.local_descriptors(images[:1])[0].shape == (4 * 3, 112)


# --- conse -------------------------------------------------------------------------------
def test_conse_dims_norms_and_text() -> None:
    enc = create_encoder("conse", device="cpu")
    assert enc.supports_text and enc.dim == 384 and enc.config()["top_k"] == 10
    emb = enc.encode(photos())
    text = enc.encode_text(["a cat", "a cup of coffee"])
    assert emb.shape == (4, 384) and text.shape == (2, 384)
    for e in (emb, text):
        assert np.allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)
    assert np.argmax(text @ emb.T, axis=1).tolist() == [0, 1]
    with pytest.raises(EncoderError, match="top_k"):
        create_encoder("conse", top_k=0)


# --- dinov2-vlad on a random-initialised small ViT with registers ------------------------
SMALL = "vit_small_patch14_reg4_dinov2"


def small_dino(**options: object):
    from epg.encoders.dinov2 import DinoV2VladEncoder

    settings = {"model": SMALL, "layer": 3, "image_size": (75, 60), "clusters": 4,
                "weights": "random", "device": "cpu", **options}
    return DinoV2VladEncoder(**settings)


def test_dinov2_hook_is_value_facet_of_patches() -> None:
    enc = small_dino()
    assert enc.crop_size == (70, 56) and enc.num_prefix_tokens == 5
    assert enc.patches_per_image == (70 // 14) * (56 // 14)
    net = enc.model
    block = net.blocks[enc.layer]
    seen: dict[str, torch.Tensor] = {}
    handle = block.norm1.register_forward_pre_hook(
        lambda _m, inp: seen.setdefault("x", inp[0].detach().clone()))
    try:
        feats = enc.patch_features(photos()[:2])
    finally:
        handle.remove()
    assert feats.shape == (2, 20, 384)
    x = seen["x"]
    assert x.shape[1] == 20 + 5
    with torch.no_grad():
        qkv = torch.nn.functional.linear(block.norm1(x), block.attn.qkv.weight,
                                         block.attn.qkv.bias)
    value = qkv[..., 2 * 384:][:, 5:]
    assert torch.allclose(feats, value, atol=1e-5)
    keys = small_dino(facet="key")
    keys._model = net
    assert torch.allclose(keys.patch_features(photos()[:2]), qkv[..., 384:768][:, 5:],
                          atol=1e-5)
    desc = enc.local_descriptors(photos()[:1])[0]
    assert desc.shape == (20, 384)
    assert np.allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)


def test_dinov2_vlad_shapes_and_norms() -> None:
    enc = small_dino(pca_dim=0)
    images = photos()
    enc.fit_prior(images)
    v = enc.map_features(images)
    assert v.shape == (4, 4 * 384) and enc.dim == 4 * 384
    assert np.allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-5)
    blocks = np.linalg.norm(v.reshape(4, 4, 384), axis=2)
    for row in blocks:
        used = row > 0
        assert np.allclose(row[used], 1 / np.sqrt(used.sum()), atol=1e-5)
        assert np.all(row[~used] == 0)


def test_dinov2_loads_local_checkpoint_file(tmp_path: Path) -> None:
    import timm
    from safetensors.torch import save_file

    source = timm.create_model(SMALL, pretrained=False, num_classes=0)
    path = tmp_path / "small.safetensors"
    save_file({k: v.contiguous() for k, v in source.state_dict().items()}, str(path))
    enc = small_dino(weights=str(path))
    assert enc.weights_source() == str(path) and "weights" not in enc.config()
    loaded = enc.model.blocks[enc.layer].attn.qkv.weight
    assert torch.equal(loaded, source.blocks[enc.layer].attn.qkv.weight)


def test_dinov2_missing_weights_and_bad_layer() -> None:
    with pytest.raises(EncoderError) as info:
        _ = small_dino(weights=None).model
    msg = str(info.value)
    assert "hf download timm/vit_small_patch14_reg4_dinov2.lvd142m" in msg and "\n" not in msg
    with pytest.raises(EncoderError, match="does not exist"):
        _ = small_dino(weights="/no/such/file.safetensors").model
    with pytest.raises(EncoderError, match="blocks 0-11"):
        small_dino(layer=12)
    assert small_dino().config()["weights"] == "random"


# --- clip on a tiny random open_clip model -----------------------------------------------
TINY = "epg-tiny-test-clip"
TINY_CFG = {"embed_dim": 32,
            "vision_cfg": {"image_size": 32, "layers": 1, "width": 64, "patch_size": 16,
                           "head_width": 32},
            "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 2,
                         "layers": 1}}


@pytest.fixture(scope="module")
def tiny_clip(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    """(checkpoint file, open_clip folder, state dict) of a random tiny CLIP."""
    import open_clip
    from safetensors.torch import save_file

    root = tmp_path_factory.mktemp("clip")
    (root / "configs").mkdir()
    (root / "configs" / f"{TINY}.json").write_text(json.dumps(TINY_CFG))
    open_clip.add_model_config(root / "configs")
    model = open_clip.create_model(TINY)
    state = {k: v.detach().clone().contiguous() for k, v in model.state_dict().items()}
    ckpt = root / "tiny.pt"
    torch.save(state, ckpt)
    folder = root / "folder"
    folder.mkdir()
    (folder / "open_clip_config.json").write_text(json.dumps(
        {"model_cfg": TINY_CFG, "preprocess_cfg": {"mean": [0.5] * 3, "std": [0.5] * 3}}))
    save_file(state, str(folder / "open_clip_model.safetensors"))
    return ckpt, folder, state


def test_clip_checkpoint_file(tiny_clip: tuple[Path, Path, dict]) -> None:
    ckpt, _, state = tiny_clip
    enc = create_encoder("clip", model=TINY, pretrained=None, weights=str(ckpt), device="cpu")
    assert enc.dim == 32 and enc.config() == {"model": TINY, "pretrained": None}
    emb = enc.encode(photos())
    text = enc.encode_text(["a cat", "a car", "a rocket"])
    assert emb.shape == (4, 32) and text.shape == (3, 32)
    for e in (emb, text):
        assert np.allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)
    loaded = enc._model.state_dict()
    assert all(torch.equal(loaded[k], v) for k, v in state.items())


def test_clip_tag_preprocessing_with_local_checkpoint(tiny_clip: tuple[Path, Path, dict],
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """A known tag whose weights are a local file: the tag's preprocessing is applied."""
    import open_clip.pretrained as registry

    ckpt, _, _ = tiny_clip
    tag = registry._pcfg(hf_hub="nobody/not-cached/", mean=(0.1, 0.2, 0.3),
                         std=(0.5, 0.5, 0.5), interpolation="bilinear", resize_mode="squash")
    monkeypatch.setitem(registry._PRETRAINED, TINY, {"fake": tag})
    enc = create_encoder("clip", model=TINY, pretrained="fake", device="cpu")
    with pytest.raises(EncoderError, match="hf download nobody/not-cached"):
        enc.encode(photos()[:1])
    enc = create_encoder("clip", model=TINY, pretrained="fake", weights=str(ckpt), device="cpu")
    assert enc.encode(photos()[:1]).shape == (1, 32)
    normalize = enc._preprocess.transforms[-1]
    assert tuple(normalize.mean) == (0.1, 0.2, 0.3)


def test_clip_open_clip_folder(tiny_clip: tuple[Path, Path, dict],
                               monkeypatch: pytest.MonkeyPatch) -> None:
    ckpt, folder, _ = tiny_clip
    monkeypatch.setenv("EPG_CLIP_WEIGHTS", str(folder))
    enc = create_encoder("clip", model=TINY, pretrained=None, device="cpu")
    assert "open_clip folder" in enc.weights_source()
    by_file = create_encoder("clip", model=TINY, pretrained=None, weights=str(ckpt),
                             device="cpu")
    assert np.allclose(enc.encode_text(["a cat"]), by_file.encode_text(["a cat"]), atol=1e-5)
    assert enc.encode(photos()[:1]).shape == (1, 32)


def test_clip_missing_weights_message() -> None:
    from epg.encoders.clip import ClipEncoder

    enc = ClipEncoder(device="cpu")
    assert enc.dim == 768
    with pytest.raises(EncoderError) as info:
        enc.encode(photos()[:1])
    msg = str(info.value)
    assert "hf download laion/CLIP-ViT-L-14-DataComp.XL-s13B-b90K" in msg and "\n" not in msg
    assert not ClipEncoder.weights_available()
    with pytest.raises(EncoderError, match="unknown pretrained tag"):
        ClipEncoder(pretrained="no-such-tag").source()
    with pytest.raises(EncoderError, match="does not exist"):
        ClipEncoder(weights="/no/such/ckpt.pt").source()
